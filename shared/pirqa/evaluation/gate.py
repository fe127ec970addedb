"""The promotion gate: does a candidate model beat everything a team could use instead?

Every candidate, first or not, is judged against the **references**: the scope's active
version (when there is one), the model shipped with Pirqa, and a classical fill (OpenCV
Telea), all on the same held-out windows of the team's own images with the same hidden pixels.

Rule (lower scores are better; a case's score is the mean absolute colour error plus the
depth error in units of the crop's depth spread, on the hidden pixels that were observed):

* at least ``min_windows`` (16) windows, every score finite;
* for every reference, the paired difference ``reference - candidate`` per window, its mean,
  and a paired bootstrap 95 % interval of that mean (``n_boot`` resamples of the windows,
  seeded): the candidate wins against the reference only if the **whole interval is above
  zero**;
* the candidate is promoted only if it wins against every reference.

So a candidate that is as good as the shipped model (an interval straddling zero) is not
promoted: it must be measurably better, on this team's data, than what the team already has.

:func:`judge` holds the decision alone (arrays in, a :class:`GateDecision` out), so that it is
tested on known score arrays. The scores come from the project's one held-out protocol,
:mod:`pirqa.evaluation.heldout` (stamp-shaped hidden pixels in held-out crops; the ``score``
metric), through :func:`heldout_scores` (``Scorer`` is the interface: per-case scores per
method).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pirqa.errors import PirqaInputError

CANDIDATE = "candidate"
MIN_WINDOWS = 16
N_BOOT = 2000
LEVEL = 0.95

# fill(channels (5, h, w), shown (h, w) bool) -> completed channels (5, h, w)
Fill = Callable[[np.ndarray, np.ndarray], np.ndarray]
# scorer(method names) -> {method: (n_windows,) scores}, the same windows for every method
Scorer = Callable[[Sequence[str]], Mapping[str, np.ndarray]]


@dataclass(frozen=True)
class Comparison:
    """The candidate against one reference on paired windows (diff = reference - candidate,
    so positive means the candidate is better)."""

    reference: str
    n_windows: int
    candidate_mean: float
    reference_mean: float
    mean_diff: float
    ci_low: float
    ci_high: float
    diff_std: float
    wins: bool


@dataclass(frozen=True)
class GateDecision:
    promote: bool
    reason: str
    n_windows: int
    comparisons: list[Comparison] = field(default_factory=list)
    rule: str = (f"promote only if, against every reference, the paired bootstrap "
                 f"{LEVEL:.0%} interval of mean(reference - candidate) is above zero, "
                 f"on >= {MIN_WINDOWS} held-out windows")

    def as_dict(self) -> dict[str, Any]:
        return {"promote": self.promote, "reason": self.reason, "n_windows": self.n_windows,
                "rule": self.rule, "comparisons": [asdict(c) for c in self.comparisons]}


def paired_bootstrap(diff: np.ndarray, *, n_boot: int = N_BOOT, seed: int = 0,
                     level: float = LEVEL) -> tuple[float, float, float]:
    """Mean of the paired differences ``diff`` (n,) and its percentile bootstrap interval.

    Returns
    -------
    mean, low, high
    """
    diff = np.asarray(diff, dtype=np.float64)
    if diff.ndim != 1 or diff.size == 0:
        raise PirqaInputError("paired differences must be a non-empty 1-D array",
                              source="diff")
    rng = np.random.default_rng([seed, 16])
    idx = rng.integers(0, diff.size, size=(n_boot, diff.size))
    means = diff[idx].mean(axis=1)  # (n_boot,)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return float(diff.mean()), float(low), float(high)


def judge(scores: Mapping[str, np.ndarray], *, candidate: str = CANDIDATE,
          min_windows: int = MIN_WINDOWS, n_boot: int = N_BOOT, seed: int = 0) -> GateDecision:
    """Decide on ``scores[candidate]`` against every other entry of ``scores`` (per-window
    scores, lower is better, the same windows in the same order for every method)."""
    if candidate not in scores:
        raise PirqaInputError(f"no scores for the candidate {candidate!r}", source="scores")
    cand = np.asarray(scores[candidate], dtype=np.float64)
    refs = {k: np.asarray(v, dtype=np.float64) for k, v in scores.items() if k != candidate}
    if not refs:
        raise PirqaInputError("the gate needs at least one reference to compare with",
                              source="scores")
    n = int(cand.size)
    for name, ref in refs.items():
        if ref.shape != cand.shape:
            raise PirqaInputError(f"{name} was scored on {ref.size} windows, the candidate on "
                                  f"{n}: the windows must be paired", source="scores")
    if n < min_windows:
        return GateDecision(False, f"only {n} held-out windows (the gate needs {min_windows}); "
                            "project more structures or raise params.held_out", n)
    if not np.isfinite(cand).all():
        return GateDecision(False, "the candidate's held-out scores are not all finite", n)
    comparisons = []
    for k, (name, ref) in enumerate(sorted(refs.items())):
        finite = np.isfinite(ref)
        diff = np.where(finite, ref, np.inf) - cand
        if not finite.all():  # a reference that breaks is beaten on those windows
            diff = np.where(finite, diff, np.abs(cand).max() + 1.0)
        mean, low, high = paired_bootstrap(diff, n_boot=n_boot, seed=seed + k)
        comparisons.append(Comparison(
            reference=name, n_windows=n, candidate_mean=float(cand.mean()),
            reference_mean=float(ref[finite].mean()) if finite.any() else math.inf,
            mean_diff=mean, ci_low=low, ci_high=high, diff_std=float(diff.std(ddof=1)),
            wins=low > 0.0))
    lost = [c for c in comparisons if not c.wins]
    if lost:
        text = "; ".join(f"{c.reference}: difference {c.mean_diff:+.4f} "
                         f"[{c.ci_low:+.4f}, {c.ci_high:+.4f}]" for c in lost)
        return GateDecision(False, f"not measurably better than {text}", n, comparisons)
    text = ", ".join(f"{c.reference} by {c.mean_diff:+.4f} [{c.ci_low:+.4f}, {c.ci_high:+.4f}]"
                     for c in comparisons)
    return GateDecision(True, f"better than {text}", n, comparisons)


# ---------------------------------------------------------------------------------------------
# held-out scoring: pirqa.evaluation.heldout, the one protocol of the project


def heldout_scores(images: Sequence[tuple[str, np.ndarray, np.ndarray]],
                   methods: Mapping[str, Fill], *, n_cases: int = MIN_WINDOWS,
                   width: int = 128, seed: int = 0) -> dict[str, np.ndarray]:
    """Per-case ``score`` (n_cases,) of each method on the same held-out crops with the same
    hidden pixels (:func:`pirqa.evaluation.heldout.make_cases` and ``score_methods``)."""
    from pirqa.evaluation import heldout

    cases = heldout.make_cases(images, n=n_cases, width=width, seed=seed)
    scores = heldout.score_methods(cases, methods)
    return {name: np.asarray(scores.values[name]["score"], dtype=np.float64)
            for name in methods}


def gate_methods(candidate: Any, references: Mapping[str, Any], *, tile: int | None = None
                 ) -> dict[str, Fill]:
    """The methods the gate compares: the candidate and reference generators as fills, and
    OpenCV Telea."""
    from pirqa.evaluation import heldout

    methods = {CANDIDATE: heldout.model_method(candidate, tile=tile)}
    methods.update({name: heldout.model_method(g, tile=tile) for name, g in references.items()})
    methods.update(heldout.classical_methods(("telea",)))
    return methods


__all__ = ["CANDIDATE", "MIN_WINDOWS", "Comparison", "Fill", "GateDecision", "Scorer",
           "gate_methods", "heldout_scores", "judge", "paired_bootstrap"]
