"""The promotion gate: the decision on known score arrays, the paired bootstrap, and the
held-out scoring on a small image (Telea, a perfect fill, a constant fill)."""

from __future__ import annotations

import numpy as np
import pytest

from pirqa.errors import PirqaInputError
from pirqa.evaluation import gate


def _scores(n: int, cand: float, refs: dict[str, float], noise: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.2, 0.4, n)  # windows differ in difficulty; pairing removes it
    out = {"candidate": base + cand + rng.normal(0, noise, n)}
    for name, offset in refs.items():
        out[name] = base + offset + rng.normal(0, noise, n)
    return out


def test_clearly_better_candidate_is_promoted_with_intervals_above_zero() -> None:
    d = gate.judge(_scores(32, 0.0, {"active": 0.05, "shipped": 0.08, "telea": 0.03}, 0.01))
    assert d.promote and d.n_windows == 32
    assert [c.reference for c in d.comparisons] == ["active", "shipped", "telea"]
    for c in d.comparisons:
        assert c.wins and 0 < c.ci_low < c.mean_diff < c.ci_high
    telea = d.comparisons[2]
    assert telea.mean_diff == pytest.approx(0.03, abs=0.01)
    assert d.as_dict()["comparisons"][0]["reference"] == "active"


def test_worse_than_one_reference_is_rejected_naming_it() -> None:
    d = gate.judge(_scores(32, 0.0, {"shipped": 0.05, "telea": -0.02}, 0.01))
    assert not d.promote
    assert "telea" in d.reason and "shipped" not in d.reason
    assert [c.wins for c in d.comparisons] == [True, False]
    assert d.comparisons[1].ci_high < 0


def test_a_tiny_difference_within_the_noise_is_not_enough() -> None:
    # the case: a 0.0007 mean difference decided a promotion
    d = gate.judge(_scores(64, 0.0, {"shipped": 0.0007}, 0.02, seed=3))
    assert not d.promote
    c = d.comparisons[0]
    assert c.ci_low < 0 < c.ci_high


def test_too_few_windows_never_promote() -> None:
    d = gate.judge(_scores(8, 0.0, {"shipped": 0.5}, 0.001))
    assert not d.promote and "only 8 held-out windows" in d.reason and d.comparisons == []
    assert gate.judge(_scores(16, 0.0, {"shipped": 0.5}, 0.001)).promote


def test_non_finite_scores() -> None:
    s = _scores(20, 0.0, {"shipped": 0.2}, 0.01)
    s["candidate"][4] = np.nan
    assert not gate.judge(s).promote
    s = _scores(20, 0.0, {"shipped": 0.2}, 0.01)
    s["shipped"][2] = np.inf  # a reference that breaks loses that window
    d = gate.judge(s)
    assert d.promote and np.isfinite(d.comparisons[0].mean_diff)


def test_unpaired_or_missing_scores_are_input_errors() -> None:
    with pytest.raises(PirqaInputError, match="paired"):
        gate.judge({"candidate": np.zeros(20), "shipped": np.zeros(19)})
    with pytest.raises(PirqaInputError, match="reference"):
        gate.judge({"candidate": np.zeros(20)})
    with pytest.raises(PirqaInputError, match="candidate"):
        gate.judge({"shipped": np.zeros(20)})


def test_paired_bootstrap_matches_the_normal_interval_and_is_seeded() -> None:
    rng = np.random.default_rng(1)
    diff = rng.normal(0.1, 0.05, 400)
    mean, lo, hi = gate.paired_bootstrap(diff, n_boot=4000)
    half = 1.96 * diff.std(ddof=1) / np.sqrt(diff.size)
    assert mean == pytest.approx(diff.mean())
    assert lo == pytest.approx(mean - half, rel=0.15, abs=5e-4)
    assert hi == pytest.approx(mean + half, rel=0.15, abs=5e-4)
    assert gate.paired_bootstrap(diff, seed=5) == gate.paired_bootstrap(diff, seed=5)


def test_heldout_scores_feed_the_gate_with_paired_cases() -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from wall_arrays import wall_image

    from pirqa.evaluation import heldout

    images = [(f"w{k}", *wall_image(64, 160, seed=k)) for k in range(2)]
    methods = {"candidate": heldout.classical_methods(("telea",))["telea"],
               "mean": heldout.mean_fill}
    scores = gate.heldout_scores(images, methods, n_cases=16, width=64, seed=2)
    again = gate.heldout_scores(images, methods, n_cases=16, width=64, seed=2)
    assert {k: v.shape for k, v in scores.items()} == {"candidate": (16,), "mean": (16,)}
    assert all(np.array_equal(scores[k], again[k]) for k in scores)  # seeded: same cases
    # Telea against a mean fill on brick walls: measurably better, so it passes
    d = gate.judge(scores)
    assert d.promote and d.comparisons[0].ci_low > 0
    # and the mean fill, judged against Telea, does not
    assert not gate.judge({"candidate": scores["mean"], "telea": scores["candidate"]}).promote
