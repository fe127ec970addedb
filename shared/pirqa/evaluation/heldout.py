"""Held-out scoring: every method completes the same crops and is judged on the same pixels.

The measurements that decide whether a model earns its keep (``train.evaluate``, the
trainer's promotion gate, the quality tests, the benchmark tables) all come from here, so a
trained model, an untrained one, a mean fill and OpenCV are compared on equal terms:

1. **Cases.** Full-height crops of held-out MCOP images; in each, a *stamp* (the missing
   region of another crop of the same images, shifted and mirrored: holes shaped like real
   erosion, not boxes) hides some of the observed pixels. The hidden pixels have a truth.
2. **Methods** are callables ``(channels (5, H, W), mask (H, W)) -> (5, H, W)`` in MCOP units:
   the learned model (:func:`model_method`), OpenCV Telea / Navier-Stokes, PatchMatch, a mean
   fill. Each sees exactly the same shown pixels.
3. **Metrics per case and method**, on the hidden pixels: depth error in metres over all of
   them, *near* the evidence (within ``NEAR_PX`` pixels of a shown pixel) and *far* from it;
   colour error (0..1); colour bias (|mean colour error| x 255: does the fill keep the site's
   colours?); local spread ratio (colour standard deviation in 5 x 5 neighbourhoods of the
   surface's pixels, fill over truth: a flat fill scores 0, a copy of the truth 1); SSIM of
   the colour near the holes (the completion pasted into the truth: only hidden pixels
   differ, so a copy of the truth scores 1); and
   ``score`` = colour error + depth error in units of the crop's depth spread (lower is
   better; what the gate compares).
4. **Paired differences** between two methods with a bootstrap 95 % interval over the cases.
5. **FID** (optional, ``score_methods(..., fid=InceptionFeatures())``): windows of
   ``FID_WINDOW`` pixels centred on hidden pixels, the completion pasted into the truth
   (only the hidden pixels change), against the same windows of the truth: a set measure
   that sees whether restored texture looks like the site's, where a per-pixel error
   rewards a blur. Use >= 200 windows for a stable figure (``FID_PER_CASE`` per case).

Everything is seeded: the same images, seed and count give the same cases.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.ndimage import distance_transform_edt, uniform_filter

from pirqa.errors import PirqaInputError
from pirqa.evaluation.metrics import ssim_map

DEPTH, ROT = 3, 4
NEAR_PX = 4  # hidden pixels within this many pixels of a shown one are "near the evidence"
SPREAD_SIZE = 5
FID_WINDOW = 64  # pixels; resized to Inception's 299
FID_PER_CASE = 4
METRICS = ("score", "depth_mae", "depth_near", "depth_far", "rgb_mae", "color_bias",
           "spread_ratio", "ssim")
LOWER_IS_BETTER = {"score": True, "depth_mae": True, "depth_near": True, "depth_far": True,
                   "rgb_mae": True, "color_bias": True, "spread_ratio": None, "ssim": False}

Method = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Case:
    """One held-out crop: ``channels`` (5, H, w) with the truth, ``shown`` what methods see,
    ``hidden`` the pixels scored (observed in the image, hidden from the methods)."""

    image_id: str
    column: int
    channels: np.ndarray
    shown: np.ndarray
    hidden: np.ndarray


def _items(images: Iterable[Any]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    out = []
    for k, item in enumerate(images):
        if hasattr(item, "channels"):
            image_id, ch, m = f"image{k}", item.channels, item.mask
        elif len(item) == 2 and hasattr(item[1], "channels"):
            image_id, ch, m = str(item[0]), item[1].channels, item[1].mask
        elif len(item) == 2:
            image_id, (ch, m) = f"image{k}", item
        else:
            image_id, ch, m = str(item[0]), item[1], item[2]
        ch = np.asarray(ch, dtype=np.float32)
        m = np.asarray(m, dtype=bool) & np.isfinite(ch[DEPTH])
        out.append((image_id, ch, m))
    if not out:
        raise PirqaInputError("no held-out images", source="images")
    if len({m.shape[0] for _, _, m in out}) > 1:
        raise PirqaInputError("held-out images must share one height", source="images")
    return out


def make_cases(images: Iterable[Any], *, n: int = 16, width: int = 128, seed: int = 0,
               hidden_range: tuple[float, float] = (0.15, 0.45),
               min_known: float = 0.3) -> list[Case]:
    """``n`` held-out crops with stamp-shaped hidden pixels.

    Parameters
    ----------
    images : McopImage-like objects, ``(id, image)``, ``(channels, mask)`` or
        ``(id, channels, mask)``.
    n : number of cases (fewer if the images do not hold them).
    width : columns per crop (full height); images narrower than this are used whole.
    hidden_range : share of a crop's observed pixels a stamp must hide.
    min_known : crops with less of their pixels observed are not used.
    """
    items = _items(images)
    rng = np.random.default_rng([seed, 11])
    cases: list[Case] = []
    attempts = 0
    while len(cases) < n and attempts < 60 * n:
        attempts += 1
        k = int(rng.integers(len(items)))
        image_id, ch, m = items[k]
        w = min(width, m.shape[1])
        c0 = int(rng.integers(0, m.shape[1] - w + 1))
        known = m[:, c0:c0 + w]
        if known.mean() < min_known:
            continue
        _, _, sm = items[int(rng.integers(len(items)))]
        if sm.shape[1] < w:
            continue
        s0 = int(rng.integers(0, sm.shape[1] - w + 1))
        stamp = ~sm[:, s0:s0 + w]
        stamp = np.roll(stamp, int(rng.integers(-m.shape[0] // 2, m.shape[0] // 2 + 1)), axis=0)
        if rng.random() < 0.5:
            stamp = stamp[:, ::-1]
        hidden = known & stamp
        share = hidden.sum() / max(known.sum(), 1)
        if not hidden_range[0] <= share <= hidden_range[1]:
            continue
        cases.append(Case(image_id, c0, ch[:, :, c0:c0 + w].copy(), known & ~hidden, hidden))
    if not cases:
        raise PirqaInputError(f"no held-out crop of {width} columns with {min_known:.0%} "
                              "observed pixels and a stamp to hide in the images",
                              source="images")
    return cases


# ---------------------------------------------------------------------------------------------
# Methods
# ---------------------------------------------------------------------------------------------


def mean_fill(channels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Every missing pixel gets the mean of the shown ones (the toy a test must beat)."""
    out = np.asarray(channels, dtype=np.float32).copy()
    for c in range(DEPTH + 1):
        out[c][~mask] = float(out[c][mask].mean())
    return out


def model_method(generator, *, tile: int | None = None) -> Method:
    """A learned generator as a method (tiled inference as in ``pirqa complete``)."""
    from pirqa.model import inpaint

    def run(channels: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return inpaint(generator, channels, mask, tile=tile)

    return run


def classical_methods(names: Sequence[str] = ("telea", "ns")) -> dict[str, Method]:
    """The classical fills by name: ``telea``, ``ns`` (OpenCV), ``patchmatch`` (when the
    package is installed), ``quilt`` (course quilting), ``mean``."""
    from pirqa.evaluation import baselines

    out: dict[str, Method] = {}
    for name in names:
        if name == "mean":
            out[name] = mean_fill
        elif name in ("telea", "ns"):
            out[name] = functools.partial(baselines.opencv_inpaint, method=name)
        elif name == "patchmatch" and hasattr(baselines, "patchmatch_inpaint"):
            out[name] = baselines.patchmatch_inpaint
        elif name == "quilt":
            out[name] = baselines.quilt_inpaint
        else:
            raise PirqaInputError(f"unknown classical method {name!r}", source="method")
    return out


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------


def local_spread(rgb: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(3, H, W) colour -> (H, W) mean over channels of the 5 x 5 standard deviation.

    With ``valid`` (H, W) bool, each neighbourhood counts only its valid pixels (where the
    surface exists): the empty pixels around a structure (openings, the gaps between faces,
    what lies beyond its outline) are not contrast of the stones.
    """
    rgb = rgb.astype(np.float64)
    size = (1, SPREAD_SIZE, SPREAD_SIZE)
    if valid is None:
        mean = uniform_filter(rgb, size=size, mode="reflect")
        sq = uniform_filter(rgb * rgb, size=size, mode="reflect")
    else:
        w = np.asarray(valid, dtype=np.float64)[None]
        rgb = np.where(w > 0, rgb, 0.0)
        n = np.maximum(uniform_filter(w, size=size, mode="reflect"), 1e-12)
        mean = uniform_filter(rgb * w, size=size, mode="reflect") / n
        sq = uniform_filter(rgb * rgb * w, size=size, mode="reflect") / n
    return np.sqrt(np.clip(sq - mean * mean, 0.0, None)).mean(axis=0)


def case_metrics(case: Case, out: np.ndarray) -> dict[str, float]:
    """The metrics of one completion of one case (see the module docstring)."""
    truth, hidden, shown = case.channels, case.hidden, case.shown
    near_mask = distance_transform_edt(~shown) <= NEAR_PX
    with np.errstate(invalid="ignore"):  # unobserved truth is +inf; only hidden pixels count
        d_err = np.abs(out[DEPTH] - truth[DEPTH])
    rgb_err = out[:3] - truth[:3]
    spread = max(float(np.std(truth[DEPTH][shown])), 1e-3)
    depth_mae = float(d_err[hidden].mean())
    rgb_mae = float(np.abs(rgb_err[:, hidden]).mean())
    near, far = hidden & near_mask, hidden & ~near_mask
    # texture is judged on the completion pasted into the truth (only the hidden pixels
    # change), so what a method puts where the truth has no surface (openings, beyond the
    # outline: never scored) does not count, and the truth itself scores SSIM 1, spread 1.
    # SSIM of colour over the hidden pixels, the map computed on the rows and columns that
    # hold them (so neighbourhoods include the evidence around the holes)
    pasted = np.where(hidden[None], np.clip(out[:3], 0, 1), truth[:3])
    rows, cols = np.nonzero(hidden)
    r0, r1 = max(rows.min() - 5, 0), rows.max() + 6
    c0, c1 = max(cols.min() - 5, 0), cols.max() + 6
    smap = ssim_map(pasted[:, r0:r1, c0:c1], truth[:3, r0:r1, c0:c1])
    surface = shown | hidden  # where the truth has a surface
    truth_spread = local_spread(truth[:3], surface)[hidden].mean()
    return {
        "score": rgb_mae + depth_mae / spread,
        "depth_mae": depth_mae,
        "depth_near": float(d_err[near].mean()) if near.any() else float("nan"),
        "depth_far": float(d_err[far].mean()) if far.any() else float("nan"),
        "rgb_mae": rgb_mae,
        "color_bias": float(np.abs(rgb_err[:, hidden].mean(axis=1)).mean() * 255.0),
        "spread_ratio": float(local_spread(pasted, surface)[hidden].mean()
                              / max(truth_spread, 1e-6)),
        "ssim": float(smap[hidden[r0:r1, c0:c1]].mean()),
    }


@dataclass
class HeldoutScores:
    """Per-case metrics of every method on the same cases: ``values[method][metric]`` is an
    ``(n_cases,)`` array."""

    cases: list[Case]
    values: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    fid: dict[str, float] = field(default_factory=dict)  # per method, when measured
    fid_windows: int = 0

    @property
    def methods(self) -> list[str]:
        return list(self.values)

    def mean(self, method: str, metric: str) -> float:
        v = self.values[method][metric]
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")

    def paired(self, a: str, b: str, metric: str = "score", *, n_boot: int = 2000,
               seed: int = 0) -> dict[str, float]:
        """Mean of ``a - b`` over the cases with a bootstrap 95 % interval."""
        d = self.values[a][metric] - self.values[b][metric]
        d = d[np.isfinite(d)]
        if d.size == 0:
            return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
        rng = np.random.default_rng(seed)
        boots = d[rng.integers(0, d.size, size=(n_boot, d.size))].mean(axis=1)
        lo, hi = np.percentile(boots, [2.5, 97.5])
        return {"mean": float(d.mean()), "lo": float(lo), "hi": float(hi), "n": int(d.size)}

    def summary(self) -> dict[str, dict[str, float]]:
        """``{method: {metric: mean over cases}}`` plus ``n_cases``."""
        return {m: {**{k: self.mean(m, k) for k in METRICS}, "n_cases": len(self.cases),
                    **({"fid": self.fid[m], "fid_windows": self.fid_windows}
                       if m in self.fid else {})}
                for m in self.values}

    def table(self, reference: str | None = None) -> str:
        """A markdown table of the means (and, against ``reference``, the paired score
        difference with its interval)."""
        fid_col = bool(self.fid)
        head = ("| method | " + " | ".join(METRICS) + (" | FID" if fid_col else "")
                + (" | score - " + reference + " [95 %] |" if reference else " |"))
        lines = [head, "|" + "---|" * (len(METRICS) + 1 + fid_col + bool(reference))]
        for m in self.values:
            cells = [f"{self.mean(m, k):.4f}" if k in ("score", "rgb_mae", "ssim",
                                                       "spread_ratio")
                     else f"{self.mean(m, k) * 100:.2f} cm" if k.startswith("depth")
                     else f"{self.mean(m, k):.1f}" for k in METRICS]
            if fid_col:
                cells.append(f"{self.fid[m]:.1f}" if m in self.fid else "")
            if reference:
                p = self.paired(m, reference)
                cells.append(f"{p['mean']:+.4f} [{p['lo']:+.4f}, {p['hi']:+.4f}]")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def fid_windows(cases: Sequence[Case], *, per_case: int = 0, size: int = 0,
                seed: int = 0) -> list[tuple[int, int, int]]:
    """``(case, row, column)`` of the top-left corners of FID windows: ``per_case`` windows of
    ``size`` pixels per case, each centred on a random hidden pixel (clipped to the crop)."""
    per_case, size = per_case or FID_PER_CASE, size or FID_WINDOW
    rng = np.random.default_rng([seed, 23])
    out = []
    for k, case in enumerate(cases):
        rows, cols = np.nonzero(case.hidden)
        h, w = case.hidden.shape
        if h < size or w < size:
            raise PirqaInputError(f"crops of {h} x {w} cannot hold {size}-pixel FID windows",
                                  source="fid")
        for j in rng.integers(0, len(rows), size=per_case):
            out.append((k, int(np.clip(rows[j] - size // 2, 0, h - size)),
                        int(np.clip(cols[j] - size // 2, 0, w - size))))
    return out


def _cut(images: Sequence[np.ndarray], windows: Sequence[tuple[int, int, int]],
         size: int) -> np.ndarray:
    return np.stack([np.clip(images[k][:3, r:r + size, c:c + size], 0.0, 1.0)
                     for k, r, c in windows])


def score_methods(cases: Sequence[Case], methods: Mapping[str, Method], *,
                  fid: Callable[[np.ndarray], np.ndarray] | None = None,
                  fid_per_case: int = 0, fid_size: int = 0) -> HeldoutScores:
    """Run every method on every case and collect the metrics.

    ``fid``: a feature extractor (``pirqa.evaluation.metrics.InceptionFeatures()``) to also
    measure each method's FID on windows around the hidden pixels (module docstring, 5)."""
    from pirqa.evaluation.metrics import fid as frechet

    scores = HeldoutScores(list(cases))
    size = fid_size or FID_WINDOW
    windows = fid_windows(cases, per_case=fid_per_case, size=size) if fid else []
    real = fid(_cut([c.channels for c in cases], windows, size)) if fid else None
    for name, method in methods.items():
        rows, pasted = [], []
        for case in cases:
            shown_channels = case.channels.copy()
            shown_channels[:DEPTH + 1, ~case.shown] = 0.0
            shown_channels[DEPTH, ~case.shown] = np.inf
            out = np.asarray(method(shown_channels, case.shown.copy()), dtype=np.float32)
            if out.shape != case.channels.shape:
                raise ValueError(f"method {name!r} returned {out.shape}, expected "
                                 f"{case.channels.shape}")
            rows.append(case_metrics(case, out))
            if fid:
                paste = case.channels[:3].copy()
                paste[:, case.hidden] = out[:3, case.hidden]
                pasted.append(paste)
        scores.values[name] = {k: np.array([r[k] for r in rows]) for k in METRICS}
        if fid and real is not None:
            scores.fid[name] = frechet(fid(_cut(pasted, windows, size)), real)
    scores.fid_windows = len(windows)
    return scores


__all__ = ["FID_PER_CASE", "FID_WINDOW", "METRICS", "Case", "HeldoutScores", "case_metrics",
           "classical_methods", "fid_windows", "local_spread", "make_cases", "mean_fill",
           "model_method", "score_methods"]
