"""Restoration quality on held-out synthetic structures (seeds never trained on), scored on the
pixels erosion removed, against OpenCV Telea, an untrained generator and a mean fill on the same
camera and the same pixels.

The bar (issue 11): geometry (depth MAE and Chamfer CD) no more than 2 % worse than Telea, and a
smaller depth error than Telea's far from the observed pixels; colours within 10/255 of the
removed truth's mean; a local colour spread 0.6-1.4x the truth's (over the surface's pixels,
the completion pasted into the truth: the truth itself scores 1). It is asserted for what a
user gets: the shipped model (``pirqa-tiny-course.pt``: course quilting's colour, a learned
depth residual) after the default site adaptation of ``pirqa complete`` (``pirqa.train.adapt``
with its defaults: ``ADAPT_STEPS`` steps on the structure's own observed columns, snapshots
scored on held-out column blocks, the best kept if it beats the start), run here with a budget
the machine cannot exhaust, so it is the product's adaptation with every step it is allowed
and the same run each time. Measured before shipping (bench/adapt_bench.py, BENCHMARKS.md
"Course quilting"): wall 9301 depth 1.62 against Telea's 1.65 cm, far 1.72 against 1.74 (the
closest margin of the bar), bias 1.5/255, spread 0.95; tower 9303 depth 1.39 against 1.55,
spread 0.98. The model shipped before it (``pirqa-tiny-synth.pt``) fails this bar on the tower
once the spread ratio no longer counts the empty pixels around the structure as the truth's
contrast (0.58). The toys are scored by the same rule and must fail it: Telea (spread
0.18-0.21) is a flat fill, a mean fill is flatter still, and the untrained generator (course
quilting's colour with Telea's depth) is no better than Telea far from the evidence.
"""

import numpy as np
import pytest

from pirqa.cloud import PointCloud
from pirqa.complete import completed_image, default_model_path, merge, synthesised_points
from pirqa.evaluation.baselines import opencv_inpaint
from pirqa.evaluation.heldout import Case, case_metrics, mean_fill
from pirqa.evaluation.metrics import chamfer
from pirqa.mcop import parse_footprint
from pirqa.mcop.project import assemble, plan_camera, project_kernel
from pirqa.model import inpaint, load_generator
from pirqa.synth import make_structure

HELD_OUT = [("wall", 9301), ("tower", 9303)]


def _in_frame(cloud: PointCloud, origin: np.ndarray) -> PointCloud:
    return PointCloud(xyz=(cloud.world() - origin).astype(np.float32), origin=origin,
                      colors=cloud.colors, crs=cloud.crs)


SPREAD = (0.6, 1.4)  # the band


def passes(row: dict, name: str, spread: tuple[float, float] = SPREAD) -> bool:
    """The bar for one method on one structure."""
    return (row[f"{name}_depth_mae"] <= 1.02 * row["telea_depth_mae"]
            and row[f"{name}_depth_far"] < row["telea_depth_far"]
            and row[f"{name}_cd"] <= 1.02 * row["telea_cd"]
            and row[f"{name}_color_bias"] <= 10.0
            and spread[0] <= row[f"{name}_spread_ratio"] <= spread[1])


@pytest.fixture(scope="module")
def scores():
    import torch

    from pirqa.model import Generator
    from pirqa.train import ADAPT_STEPS, adapt

    generator = load_generator(default_model_path())
    torch.manual_seed(0)
    untrained = Generator(generator.config).eval()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the bench measured it: the same arithmetic, the same run
    rows = []
    for kind, seed in HELD_OUT:
        sample = make_structure(kind, seed=seed, n_points=80_000, height_m=2.2)
        fp = parse_footprint(sample.footprint)
        observed = sample.input
        truth = _in_frame(sample.truth, observed.origin)
        cam = plan_camera(observed, fp, height_px=256)
        image = assemble(observed, fp, cam, *project_kernel(observed.xyz, cam))
        full = assemble(truth, fp, cam, *project_kernel(truth.xyz, cam))
        region = ~image.mask & full.mask  # removed by erosion, present in the truth
        row = {"kind": kind, "seed": seed, "pixels": int(region.sum())}
        row["input_cd"] = chamfer(observed.world(), truth.world())["CD"]
        case = Case(f"{kind}{seed}", 0, full.channels, image.mask, region)
        adapted = adapt(generator, image, budget_s=3600.0)  # the product's default, every step
        row["adaptation"] = adapted.to_dict()
        assert adapted.steps == ADAPT_STEPS, row["adaptation"]  # not cut short by the budget
        for name, channels in (
                ("ours", inpaint(adapted.generator, image.channels, image.mask, tile=512)),
                ("untrained", inpaint(untrained, image.channels, image.mask, tile=512)),
                ("telea", opencv_inpaint(image.channels, image.mask)),
                ("mean", mean_fill(image.channels, image.mask))):
            done = completed_image(image, channels)
            metrics = case_metrics(case, done.channels)
            for key in ("depth_mae", "depth_far", "color_bias", "spread_ratio", "ssim"):
                row[f"{name}_{key}"] = metrics[key]
            xyz, rgb, _, _ = synthesised_points(image, done, observed)
            completed = merge(observed, xyz, rgb)
            row[f"{name}_cd"] = chamfer(completed.world(), truth.world())["CD"]
        rows.append(row)
    torch.set_num_threads(threads)
    return rows


def test_completion_is_closer_to_the_truth_than_the_eroded_input(scores):
    for row in scores:
        assert row["pixels"] > 1000, row
        assert row["ours_cd"] < row["input_cd"], row


def test_shipped_model_meets_the_bar_on_every_held_out_structure(scores):
    for row in scores:
        assert passes(row, "ours"), row


def test_the_bar_fails_for_the_toys(scores):
    # the same rule must tell a flat fill: otherwise it measures nothing
    for row in scores:
        for toy in ("telea", "untrained", "mean"):
            assert not passes(row, toy), (toy, row)
