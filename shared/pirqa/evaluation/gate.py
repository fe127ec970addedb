"""The promotion gate: does a candidate model beat everything a team could use instead?

Every candidate, first or not, is judged against the **references**: the scope's active
version (when there is one), the model shipped with Pirqa, and a classical fill (OpenCV
Telea), all on the same held-out windows of the team's own images with the same hidden pixels.

Rule (lower scores are better; a window's score is the mean absolute colour error plus the
depth error in units of the window's depth spread, on the hidden pixels that were observed):

* at least ``min_windows`` (16) windows, every score finite;
* for every reference, the paired difference ``reference - candidate`` per window, its mean,
  and a paired bootstrap 95 % interval of that mean (``n_boot`` resamples of the windows,
  seeded): the candidate wins against the reference only if the **whole interval is above
  zero**;
* the candidate is promoted only if it wins against every reference.

So a candidate that is as good as the shipped model (an interval straddling zero) is not
promoted: it must be measurably better, on this team's data, than what the team already has.

:func:`judge` holds the decision alone (arrays in, a :class:`GateDecision` out), so that it is
tested on known score arrays; :func:`score_windows` is the held-out scoring the trainer feeds
it (``Scorer`` is the interface: per-window scores per method).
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
DEPTH = 3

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
# held-out scoring


@dataclass(frozen=True)
class HeldOutWindow:
    """One held-out window with its hidden pixels: the crop (full height, ``context``
    columns either side) and, in crop coordinates, the pixels shown and hidden."""

    image: str
    channels: np.ndarray  # (5, H, w) float32
    shown: np.ndarray  # (H, w) bool: observed and not hidden
    hidden: np.ndarray  # (H, w) bool: observed, hidden from the methods, scored


def _boxes(rng: np.random.Generator, size: int, fraction: float) -> np.ndarray:
    """Random boxes covering about ``fraction`` of a ``size x size`` window."""
    holes = np.zeros((size, size), bool)
    while holes.mean() < fraction:
        h, w = (int(v) for v in rng.integers(max(2, size // 8), max(3, size // 2) + 1, 2))
        y, x = (int(v) for v in rng.integers(0, size - min(h, size) + 1, 2))
        holes[y:y + h, x:x + w] = True
    return holes


def heldout_windows(images: Sequence[tuple[str, np.ndarray, np.ndarray]], *, n_windows: int,
                    window: int, seed: int = 0, hole_fraction: float = 0.4,
                    context: int | None = None, min_known: float = 0.95
                    ) -> list[HeldOutWindow]:
    """Up to ``n_windows`` non-overlapping ``window x window`` windows with ``>= min_known``
    known pixels from ``images`` ((id, channels (5, H, W), mask (H, W))), each with random
    boxes over ``hole_fraction`` of it hidden; seeded, so every method gets the same."""
    from pirqa.patchbank import known_windows

    context = window if context is None else context
    rng = np.random.default_rng([seed, 23])
    candidates = []
    for k, (_, _, mask) in enumerate(images):
        ys, xs = known_windows(mask, window, min_known, stride=max(1, window // 4))
        candidates += [(k, int(y), int(x)) for y, x in zip(ys, xs, strict=True)]
    order = rng.permutation(len(candidates))
    taken: list[tuple[int, int, int]] = []
    for i in order:
        k, y, x = candidates[int(i)]
        if any(k == k2 and abs(y - y2) < window and abs(x - x2) < window
               for k2, y2, x2 in taken):
            continue
        taken.append((k, y, x))
        if len(taken) == n_windows:
            break
    out = []
    for k, y, x in sorted(taken):
        image_id, channels, mask = images[k]
        lo, hi = max(x - context, 0), min(x + window + context, mask.shape[1])
        ch = np.asarray(channels[:, :, lo:hi], np.float32)
        m = np.asarray(mask[:, lo:hi], bool)
        hidden = np.zeros_like(m)
        hidden[y:y + window, x - lo:x - lo + window] = _boxes(rng, window, hole_fraction)
        hidden &= m
        if hidden.any():
            out.append(HeldOutWindow(image_id, ch, m & ~hidden, hidden))
    return out


def window_score(out: np.ndarray, w: HeldOutWindow) -> float:
    """Mean colour error plus depth error in units of the crop's depth spread (hidden pixels)."""
    truth = w.channels[:, w.hidden]
    spread = max(float(np.std(w.channels[DEPTH][w.shown])), 1e-3)
    rgb = float(np.abs(out[:DEPTH, w.hidden] - truth[:DEPTH]).mean())
    depth = float(np.abs(out[DEPTH, w.hidden] - truth[DEPTH]).mean())
    return rgb + depth / spread


def score_windows(windows: Sequence[HeldOutWindow], methods: Mapping[str, Fill]
                  ) -> dict[str, np.ndarray]:
    """Per-window scores (n_windows,) of each method on the same windows."""
    scores: dict[str, np.ndarray] = {}
    for name, fill in methods.items():
        values = []
        for w in windows:
            ch = w.channels.copy()
            ch[:DEPTH + 1, ~w.shown] = 0.0  # nothing of the hidden pixels leaks; rotation is
            # known everywhere (the guide's), as in a real completion
            out = np.asarray(fill(ch, w.shown))
            values.append(window_score(out, w) if np.isfinite(out[:, w.hidden]).all()
                          else math.inf)
        scores[name] = np.asarray(values, dtype=np.float64)
    return scores


def telea_fill(channels: np.ndarray, shown: np.ndarray) -> np.ndarray:
    """The classical reference: OpenCV Telea on every channel."""
    from pirqa.evaluation.baselines import opencv_inpaint

    return opencv_inpaint(channels, shown, method="telea")


def generator_fill(generator: Any, *, tile: int | None = None) -> Fill:
    """A learned reference or candidate as a fill."""
    from pirqa.model import inpaint

    def fill(channels: np.ndarray, shown: np.ndarray) -> np.ndarray:
        return inpaint(generator, channels, shown, tile=tile)

    return fill


def window_scorer(windows: Sequence[HeldOutWindow], methods: Mapping[str, Fill]) -> Scorer:
    """The :data:`Scorer` of ``methods`` on ``windows``."""
    return lambda names: score_windows(windows, {n: methods[n] for n in names})


__all__ = ["MIN_WINDOWS", "Comparison", "Fill", "GateDecision", "HeldOutWindow", "Scorer",
           "generator_fill", "heldout_windows", "judge", "paired_bootstrap", "score_windows",
           "telea_fill", "window_scorer", "window_score"]
