"""What a user chooses in a completion: the method, the evidence gate, the site adaptation;
and the one-line refusals of bad choices (``pirqa complete`` in a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from pirqa.complete import complete_structure, observed_share, write_artifacts
from pirqa.errors import PirqaInputError
from pirqa.io import read_cloud, write_cloud
from pirqa.mcop import load_footprint, parse_footprint
from pirqa.model import Generator, GeneratorConfig
from pirqa.synth import make_structure

REAL = Path(__file__).parents[1] / "data" / "real"


@pytest.fixture(scope="module")
def wall():
    sample = make_structure("wall", seed=9101, n_points=15_000, height_m=2.0)
    return sample.input, parse_footprint(sample.footprint), sample.footprint


@pytest.fixture(scope="module")
def fill(wall):
    """``fill(method)``: the wall completed by a classical method (guide 2 m, no mesh), once
    per method for the module (PatchMatch takes seconds)."""
    cloud, fp, _ = wall
    done: dict = {}

    def get(method: str):
        if method not in done:
            done[method] = complete_structure(cloud, fp, None, method=method, mesh=False,
                                              guide=2.0)
        return done[method]

    return get


# the adaptation tests' image: 128 rows of 4 cm hold the 2 m guide in a quarter of the
# default image's pixels (what they show does not depend on the pixel)
SMALL = {"pixel_size": 0.04, "height_px": 128}


@pytest.fixture(scope="module")
def generator():
    torch.manual_seed(0)
    return Generator(GeneratorConfig.named("tiny"))


def roof_only(cloud, keep_above: float):
    """The cloud as an aerial scan sees it: only the points near the top."""
    from pirqa.cloud import PointCloud

    z = cloud.xyz[:, 2]
    keep = z > z.min() + keep_above
    return PointCloud(xyz=cloud.xyz[keep], origin=cloud.origin, colors=cloud.colors[keep],
                      crs=cloud.crs)


@pytest.mark.parametrize("method", ["telea", "ns", "patchmatch", "quilt"])
def test_classical_methods_give_the_same_artifacts(fill, method, tmp_path):
    result = fill(method)
    n = len(result.observed)
    assert np.array_equal(result.cloud.xyz[:n], result.observed.xyz)  # evidence unchanged
    assert result.cloud.extra["synthesised"][n:].all() and len(result.cloud) > n + 1000
    image = result.image_out
    assert image.mask.all() and np.isfinite(image.channels).all()
    known = result.image_in.mask
    assert np.array_equal(image.channels[:, known], result.image_in.channels[:, known])
    paths = write_artifacts(result, tmp_path, model="ignored")
    report = json.loads(paths["report.json"].read_text())
    assert report["method"] == method and report["model"] == ""
    assert method in report["provenance"] and "adaptation" not in report
    assert {"completed.ply", "completed.laz", "input.mcop.npz", "output.mcop.npz",
            "before_after.png"} <= set(paths)


@pytest.mark.parametrize("exemplar", ["patchmatch", "quilt"])
def test_exemplar_fills_copy_texture_where_telea_smooths(fill, exemplar):
    """The exemplar fills keep the stones' local spread; Telea's diffusion flattens it."""
    image = fill("telea").image_in
    assert np.array_equal(fill(exemplar).image_in.mask, image.mask)  # the same image
    holes = ~image.mask

    def spread(channels):  # mean |difference| of horizontally adjacent hole pixels
        g = channels[:3].mean(axis=0)
        both = holes[:, 1:] & holes[:, :-1]
        return float(np.abs(g[:, 1:] - g[:, :-1])[both].mean())

    telea = spread(fill("telea").image_out.channels)  # the fills (rotation: the guide's)
    patch = spread(fill(exemplar).image_out.channels)
    observed = image.mask[:, 1:] & image.mask[:, :-1]
    g = image.channels[:3].mean(axis=0)
    truth = float(np.abs(g[:, 1:] - g[:, :-1])[observed].mean())
    assert patch > 2 * telea and patch > 0.3 * truth


def test_report_tells_a_flat_fill_from_a_textured_one(fill, tmp_path):
    """report.json's texture block: the restored pixels' local spread against the observed
    ones (no truth needed), and their mean colours."""
    texture = {}
    for method in ("telea", "patchmatch"):
        paths = write_artifacts(fill(method), tmp_path / method)
        texture[method] = json.loads(paths["report.json"].read_text())["texture"]
    flat, copied = texture["telea"], texture["patchmatch"]
    assert flat["restored_pixels"] > 1000 and flat["observed_pixels"] > 1000
    assert flat["spread_observed"] == pytest.approx(copied["spread_observed"], rel=1e-6)
    assert flat["spread_ratio_to_observed"] < 0.5 * copied["spread_ratio_to_observed"]
    assert copied["spread_ratio_to_observed"] > 0.4
    for t in (flat, copied):  # both fills keep the site's colours
        assert max(abs(a - b) for a, b in zip(t["color_mean_restored"],
                                              t["color_mean_observed"], strict=True)) < 40


def test_unknown_method_and_negative_budget_are_refused(wall, generator):
    cloud, fp, _ = wall
    with pytest.raises(PirqaInputError, match="unknown method 'magic'"):
        complete_structure(cloud, fp, generator, method="magic")
    with pytest.raises(PirqaInputError, match="0 or more minutes"):
        complete_structure(cloud, fp, generator, adapt_minutes=-1)
    with pytest.raises(PirqaInputError, match="between 0 and 1"):
        complete_structure(cloud, fp, generator, min_observed=1.5)


def test_observed_share_counts_faces_not_scan_density():
    """An intact wall reads as observed whether scanned densely or at twice the pixel."""
    from pirqa.mcop import project_cloud

    shares = []
    for n in (15_000, 60_000):
        sample = make_structure("wall", seed=9101, n_points=n, height_m=2.0)
        fp = parse_footprint(sample.footprint)
        shares.append((observed_share(project_cloud(sample.truth, fp, guide=2.0)),
                       observed_share(project_cloud(sample.input, fp, guide=2.0))))
    (truth_sparse, eroded_sparse), (truth_dense, eroded_dense) = shares
    assert truth_sparse > 0.9 and truth_dense > 0.9
    assert abs(eroded_sparse - eroded_dense) < 0.1 and eroded_dense < 0.8 * truth_dense


def test_observed_share_is_reported(fill):
    result = fill("telea")
    share = result.stats["observed_share"]
    assert share == round(observed_share(result.image_in), 4)
    assert 0.2 < share < 0.95  # an eroded synthetic wall: much seen, much missing
    assert result.stats["min_observed"] == 0.10


def test_a_roof_only_scan_is_refused_by_the_evidence_gate(wall):
    cloud, fp, _ = wall
    roof = roof_only(cloud, keep_above=1.85)
    with pytest.raises(PirqaInputError) as err:
        complete_structure(roof, fp, None, method="telea", mesh=False, guide=2.0)
    assert err.value.source == "min_observed"
    assert "faces below the guide were observed" in err.value.message
    assert "--min-observed" in err.value.message and "\n" not in err.value.message
    # the override named in the message lets it through
    done = complete_structure(roof, fp, None, method="telea", mesh=False, guide=2.0,
                              min_observed=0.0)
    assert done.stats["observed_share"] < 0.10


def test_the_real_aerial_house_is_refused(tmp_path):
    """IGN LiDAR HD over a house sees its roof: almost none of its walls."""
    cloud = read_cloud(REAL / "ign_lidarhd_houses_subset.laz")
    fp = load_footprint(REAL / "ign_house1_footprint.geojson")
    with pytest.raises(PirqaInputError, match=r"only 2\.8% of the structure's faces"):
        complete_structure(cloud, fp, None, method="telea", mesh=False)


# --------------------------------------------------------------------------- adaptation


@dataclass
class Adapted:
    generator: object
    adopted: bool
    steps: int
    seconds: float
    score_before: float
    score_after: float
    reason: str


class StandIn:
    """A stand-in for ``pirqa.train.adapt`` (this test's own): records its call, returns a
    generator that marks the image it fills, adopted or not as told."""

    def __init__(self, adopted: bool) -> None:
        self.adopted = adopted
        self.calls: list[dict] = []

    def __call__(self, generator, image, *, budget_s, progress):
        self.calls.append({"generator": generator, "shape": image.channels.shape,
                           "budget_s": budget_s})
        progress(0.5)
        progress(1.0)
        torch.manual_seed(1)
        other = Generator(GeneratorConfig.named("tiny"))
        return Adapted(generator=other if self.adopted else generator, adopted=self.adopted,
                       steps=7, seconds=0.25, score_before=0.5,
                       score_after=0.375 if self.adopted else 0.625, reason="told so")


@pytest.mark.parametrize("adopted", [True, False])
def test_adaptation_runs_first_and_is_reported(wall, generator, adopted, tmp_path):
    cloud, fp, _ = wall
    stand_in = StandIn(adopted)
    stages = []
    result = complete_structure(cloud, fp, generator, guide=2.0, mesh=False, tile=256,
                                adapt_minutes=0.5, adapt=stand_in, **SMALL,
                                progress=lambda s, f: stages.append((s, f)))
    assert len(stand_in.calls) == 1
    call = stand_in.calls[0]
    assert call["generator"] is generator and call["budget_s"] == 30.0
    assert call["shape"] == result.image_in.channels.shape
    names = [s for s, _ in stages]
    assert names.index("project") < names.index("adapt") < names.index("inpaint")
    fractions = [f for _, f in stages]
    assert fractions == sorted(fractions)
    report = result.stats["adaptation"]
    assert report == {"budget_s": 30.0, "adopted": adopted, "steps": 7, "seconds": 0.25,
                      "score_before": 0.5, "score_after": 0.375 if adopted else 0.625,
                      "gain": 0.125 if adopted else -0.125, "reason": "told so"}
    assert (result.adapted is not None) == adopted
    # the adapted generator filled the image when adopted, the given one otherwise
    from pirqa.model import inpaint

    used = result.adapted if adopted else generator
    expect = inpaint(used, result.image_in.channels, result.image_in.mask, tile=256)
    holes = ~result.image_in.mask
    np.testing.assert_array_equal(result.image_out.channels[:4][:, holes],
                                  expect[:4][:, holes])
    paths = write_artifacts(result, tmp_path)
    assert json.loads(paths["report.json"].read_text())["adaptation"]["adopted"] == adopted


def test_no_adaptation_for_a_zero_budget_or_a_classical_method(wall, generator):
    cloud, fp, _ = wall
    stand_in = StandIn(True)
    done = complete_structure(cloud, fp, generator, guide=2.0, mesh=False, tile=256,
                              adapt_minutes=0, adapt=stand_in, **SMALL)
    assert "adaptation" not in done.stats
    done = complete_structure(cloud, fp, None, method="telea", guide=2.0, mesh=False,
                              adapt_minutes=3, adapt=stand_in, **SMALL)
    assert "adaptation" not in done.stats and not stand_in.calls


# --------------------------------------------------------------------------- the CLI


def pirqa(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "pirqa.cli", *args], capture_output=True,
                          text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def wall_files(wall, tmp_path_factory):
    cloud, _, footprint = wall
    folder = tmp_path_factory.mktemp("cli")
    write_cloud(folder / "wall.ply", cloud)
    (folder / "wall.geojson").write_text(json.dumps(footprint))
    return folder


@pytest.mark.parametrize("args, says", [
    (["--method", "magic"], "method: unknown method 'magic'; use one of model, telea, ns"),
    (["--adapt-minutes", "-1"], "adapt_minutes: the adaptation budget must be 0 or more"),
    (["--min-observed", "2"], "min_observed: the minimum observed share must be between 0"),
    (["--guide-height", "12", "--pixel-size", "0.02", "--height-px", "384", "--method", "telea"],
     "--height-px: the guide reaches 12.00 m but 384 rows of 0.02 m hold"),
])
def test_cli_refuses_bad_choices_in_one_line(wall_files, args, says):
    out = wall_files / "out-bad"
    done = pirqa("complete", str(wall_files / "wall.ply"), "--footprint",
                 str(wall_files / "wall.geojson"), "--out-dir", str(out), *args)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pirqa complete: error: ")
    assert says in lines[0]
    assert not out.exists()


def test_cli_refuses_the_aerial_house(tmp_path):
    """The real IGN scan: one line naming the share and the override, nothing written."""
    out = tmp_path / "refused"
    done = pirqa("complete", str(REAL / "ign_lidarhd_houses_subset.laz"), "--footprint",
                 str(REAL / "ign_house1_footprint.geojson"), "--out-dir", str(out))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "min_observed: only 2.8% of the structure's faces" in lines[0]
    assert "--min-observed 0.028" in lines[0]
    assert not out.exists()


def test_the_real_adaptation_keeps_its_budget(wall, generator):
    """pirqa.train.adapt itself, through the pipeline: within its budget, and reported."""
    cloud, fp, _ = wall
    done = complete_structure(cloud, fp, generator, guide=2.0, mesh=False, tile=256,
                              adapt_minutes=0.25)
    report = done.stats["adaptation"]
    assert report["budget_s"] == 15.0 and report["seconds"] <= 15.0 + 5.0
    assert report["reason"] and isinstance(report["adopted"], bool)
    assert (done.adapted is not None) == report["adopted"]
    if report["score_before"] is not None and report["score_after"] is not None:
        assert report["gain"] == pytest.approx(report["score_before"] - report["score_after"])
        assert report["adopted"] == (report["score_after"] < report["score_before"])
