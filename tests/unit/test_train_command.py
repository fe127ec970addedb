"""``pirqa train`` on a folder of MCOP files: train, refuse to overwrite, resume."""

from __future__ import annotations

import json

import pytest
import torch
from wall_arrays import wall_mcop

from pirqa.cli import main
from pirqa.mcop import save_mcop
from pirqa.model import load_generator
from pirqa.train import GENERATOR, LAST, read_checkpoint


@pytest.fixture
def mcop_dir(tmp_path):
    folder = tmp_path / "mcop"
    for i in range(2):
        save_mcop(folder / f"wall{i}.npz", wall_mcop(32, 150 + 30 * i, seed=i))
    return folder


def test_train_command_trains_refuses_to_overwrite_and_resumes(mcop_dir, tmp_path, capsys):
    torch.set_num_threads(1)
    out = tmp_path / "ckpt"
    common = ["train", "--data", str(mcop_dir), "--out", str(out), "--crop-width", "64",
              "--batch-size", "2", "--log-every", "1", "--method", "patch"]
    assert main([*common, "--steps", "1"]) == 0
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert lines[-1]["step"] == 1 and "cons" in lines[-1]
    ckpt = read_checkpoint((out / LAST).read_bytes())
    assert [m["id"] for m in ckpt["manifest"]] == ["wall0", "wall1"]
    assert load_generator(out / GENERATOR).config.ngf == 16  # tiny

    assert main([*common, "--steps", "2"]) == 2  # would overwrite a checkpoint
    assert "--resume" in capsys.readouterr().err

    assert main([*common, "--steps", "2", "--resume"]) == 0
    captured = capsys.readouterr()
    assert [json.loads(s)["step"] for s in captured.out.splitlines()] == [2]
    assert "resumed at step 1" in captured.err
    assert read_checkpoint((out / LAST).read_bytes())["step"] == 2


def test_train_command_reports_missing_data(tmp_path, capsys):
    code = main(["train", "--data", str(tmp_path / "nothing*.npz"), "--out", str(tmp_path)])
    assert code == 2 and "no MCOP files" in capsys.readouterr().err
