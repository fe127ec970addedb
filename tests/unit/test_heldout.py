"""Held-out scoring: the measurements tell a copy of the truth, Telea and a flat fill apart."""

from __future__ import annotations

import numpy as np
import pytest
from wall_arrays import wall_image

from pirqa.errors import PirqaInputError
from pirqa.evaluation.heldout import (
    classical_methods,
    local_spread,
    make_cases,
    mean_fill,
    score_methods,
)


@pytest.fixture(scope="module")
def images():
    return [(f"w{i}", *wall_image(32, 200, seed=20 + i)) for i in range(2)]


def _oracle(cases):
    """A 'method' that returns the truth of whichever case it is given (matched by shown)."""
    def run(channels, mask):
        for case in cases:
            if np.array_equal(case.shown, mask):
                return case.channels.copy()
        raise AssertionError("unknown case")
    return run


def test_cases_are_seeded_and_hide_only_observed_pixels(images):
    a = make_cases(images, n=6, width=64, seed=3)
    b = make_cases(images, n=6, width=64, seed=3)
    c = make_cases(images, n=6, width=64, seed=4)
    assert len(a) == 6
    assert all(np.array_equal(x.hidden, y.hidden) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x.hidden, y.hidden) for x, y in zip(a, c, strict=True))
    for case in a:
        assert case.hidden.any() and not (case.hidden & case.shown).any()
        observed = np.isfinite(case.channels[3])
        assert observed[case.hidden].all()  # every scored pixel has a truth


def test_the_truth_scores_perfectly_and_a_flat_fill_has_no_spread(images):
    cases = make_cases(images, n=8, width=64, seed=0)
    scores = score_methods(cases, {"truth": _oracle(cases), "mean": mean_fill,
                                   **classical_methods(("telea",))})
    assert scores.mean("truth", "score") == pytest.approx(0.0, abs=1e-9)
    assert scores.mean("truth", "spread_ratio") == pytest.approx(1.0)
    assert scores.mean("truth", "ssim") == pytest.approx(1.0)
    assert scores.mean("mean", "spread_ratio") < 0.5 * scores.mean("truth", "spread_ratio")
    # Telea beats a mean fill on depth, and the paired interval says so
    diff = scores.paired("telea", "mean", "depth_mae")
    assert diff["hi"] < 0 and diff["n"] == 8
    assert "| telea |" in scores.table("mean")


def test_local_spread_of_a_flat_image_is_zero():
    assert local_spread(np.full((3, 10, 10), 0.4)).max() == pytest.approx(0.0, abs=1e-6)
    rng = np.random.default_rng(0)
    assert local_spread(rng.random((3, 10, 10))).mean() > 0.1


def test_no_usable_crop_is_a_clear_error():
    ch = np.zeros((5, 16, 40), np.float32)
    ch[3] = np.inf
    mask = np.zeros((16, 40), bool)
    with pytest.raises(PirqaInputError, match="no held-out crop"):
        make_cases([("empty", ch, mask)], n=2, width=32)


def test_fid_sees_a_flat_fill_and_is_zero_for_the_truth(images):
    from pirqa.evaluation.metrics import InceptionFeatures

    # 8 cases, 2 windows each: 16 windows per set, three sets through Inception-v3 at
    # 299 x 299 on one CPU thread (4 each took twice as long for the same verdicts)
    cases = make_cases(images, n=8, width=64, seed=0)
    scores = score_methods(cases, {"truth": _oracle(cases), "mean": mean_fill},
                           fid=InceptionFeatures(), fid_per_case=2, fid_size=32)
    assert scores.fid_windows == 16
    assert scores.fid["truth"] == pytest.approx(0.0, abs=1e-6)
    assert scores.fid["mean"] > 1.0
    assert scores.summary()["mean"]["fid"] == scores.fid["mean"]
    assert "| FID |" in scores.table().replace(" FID |", "| FID |", 1) or "FID" in scores.table()


def test_the_truth_itself_scores_a_spread_ratio_of_one_and_ssim_one():
    # a structure with empty pixels (an opening, the sky above its outline) next to the
    # removed ones: what a method puts there is never scored, and the truth pasted back must
    # score spread 1 and SSIM 1 (they scored 0.50 and 0.31 on test tower 9303 while the empty
    # pixels' zeros counted as contrast of the truth); a flat fill stays far below
    from pirqa.evaluation.heldout import Case, case_metrics, mean_fill

    rng = np.random.default_rng(0)
    h, w = 64, 160
    truth = np.zeros((5, h, w), np.float32)
    truth[:3] = rng.uniform(0.3, 0.7, (3, h, w))
    truth[3] = 5.0
    surface = np.ones((h, w), bool)
    surface[:12] = False  # beyond the outline
    surface[30:40, 70:90] = False  # an opening
    truth[:3, ~surface] = 0.0
    truth[3, ~surface] = np.inf
    hidden = np.zeros((h, w), bool)
    hidden[12:30, 40:120] = True
    hidden &= surface
    shown = surface & ~hidden
    case = Case("opening", 0, truth, shown, hidden)
    pasted = truth.copy()
    pasted[:3, ~surface] = 0.9  # a method's fill where there is no surface
    pasted[3, ~surface] = 4.0
    m = case_metrics(case, pasted)
    assert m["spread_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert m["ssim"] == pytest.approx(1.0, abs=1e-9)
    assert m["color_bias"] == 0.0 and m["depth_mae"] == 0.0
    flat = case_metrics(case, mean_fill(np.where(shown[None], truth, 0), shown))
    assert flat["spread_ratio"] < 0.3 and flat["ssim"] < 0.5
