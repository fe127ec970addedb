"""``pirqa inpaint``: a model fills an MCOP file; known pixels are untouched."""

from __future__ import annotations

import numpy as np
import torch
from wall_arrays import wall_mcop

from pirqa.cli import main
from pirqa.mcop import load_mcop, save_mcop
from pirqa.model import Generator, GeneratorConfig, save_generator


def test_inpaint_command_fills_every_pixel_and_keeps_known_ones(tmp_path, capsys):
    torch.manual_seed(0)
    model = tmp_path / "generator.pt"
    model.write_bytes(save_generator(Generator(GeneratorConfig.named("tiny"))))
    image = wall_mcop(32, 300, seed=4)
    save_mcop(tmp_path / "in.npz", image)
    out = tmp_path / "out.npz"
    code = main(["inpaint", str(tmp_path / "in.npz"), "--model", str(model), "--out", str(out),
                 "--tile", "128"])
    assert code == 0 and "pixels filled" in capsys.readouterr().err
    done = load_mcop(out)
    assert done.mask.all() and np.isfinite(done.channels).all()
    assert np.array_equal(done.channels[:, image.mask], image.channels[:, image.mask])
    assert done.meta["inpainted"]["observed_fraction"] == float(image.mask.mean())
    np.testing.assert_array_equal(done.centers, image.centers)  # same camera


def test_inpaint_command_rejects_a_bad_model(tmp_path, capsys):
    save_mcop(tmp_path / "in.npz", wall_mcop(16, 40))
    (tmp_path / "bad.pt").write_bytes(b"nope")
    code = main(["inpaint", str(tmp_path / "in.npz"), "--model", str(tmp_path / "bad.pt"),
                 "--out", str(tmp_path / "o.npz")])
    assert code == 2 and "checkpoint" in capsys.readouterr().err
