"""The evaluation harness: the paper's protocol (§4.2) for every method on the same pixels.

``run_eval(images, methods, out_dir=...)``:

1. build the incomplete set once (:func:`pirqa.evaluation.masks.make_incomplete_set`);
2. pick the evaluation windows once: up to ``n_windows`` windows of the stamp size, each
   centred on a removed pixel drawn uniformly from all removed pixels (seeded);
3. run every method: the learned ones train on the incomplete images only (same seed, same
   number of steps, same generator size), then complete them; the others complete directly;
4. score every method on the same removed pixels and the same windows;
5. write ``results.json`` and ``results.md`` (the paper's two tables, plus run details).

What the scores are
-------------------
- *Texture*: R, G, B (0..1). *Geometry*: depth normalised per image to 0..1 over the 1st..99th
  percentile of its observed depths (so a geometry MAE of 0.01 is 1 % of that image's depth
  span; the MAE in metres is in the run details and the JSON).
- MAE, PSNR (dB, ``data_range`` 1, capped at 100) and SSIM (Gaussian 11 x 11 window) over all
  removed pixels of all images, pooled. SSIM is computed on the whole image with the
  prediction at the removed pixels and the truth elsewhere, and averaged over the removed
  pixels; pixels never observed hold 0 in both (there is nothing to score there).
- FID between the windows of the truth and of the prediction (same composites), Inception
  features of windows resized to 299 x 299 (standard); geometry FID on the normalised
  depth as three grey channels.
- Chamfer P, C, CD in centimetres per image between the reprojected prediction at the removed
  pixels and the reprojected removed truth, averaged over images weighted by their removed
  pixels (an image with a few removed pixels does not count as much as one with thousands).
- A method that leaves removed pixels without a prediction (the point baseline: where no
  surface point lands) is scored there with the mean of the image's kept pixels, and its
  Chamfer P uses only the points it did predict; ``coverage`` reports the fraction.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pirqa.errors import PirqaInputError
from pirqa.evaluation import DEFAULT_STEPS, N_WINDOWS, PAPER_WINDOWS  # noqa: F401  (re-exported)
from pirqa.evaluation import baselines as bl
from pirqa.evaluation.heldout import local_spread
from pirqa.evaluation.masks import WINDOW, IncompleteSet, make_incomplete_set
from pirqa.evaluation.metrics import (
    FID_SIZE,
    InceptionFeatures,
    chamfer,
    depth_range,
    fid,
    normalise_depth,
    psnr_from_mse,
    ssim_map,
)
from pirqa.mcop.image import DEPTH, ROT, McopImage

DEFAULT_METHODS = bl.METHODS
RESULTS_JSON, RESULTS_MD = "results.json", "results.md"


@dataclass
class Prediction:
    """One method's output on one image: channels, and which removed pixels it predicted."""

    channels: np.ndarray  # (5, H, W) float32, MCOP units
    covered: np.ndarray  # (H, W) bool: removed pixels with a prediction


@dataclass
class MethodResult:
    key: str
    label: str
    status: str = "ok"  # ok | not run
    reason: str | None = None
    texture: dict[str, float] = field(default_factory=dict)
    geometry: dict[str, float] = field(default_factory=dict)
    chamfer_cm: dict[str, float] = field(default_factory=dict)
    coverage: float | None = None
    train_seconds: float | None = None
    infer_seconds: float | None = None
    steps: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return _clean({"key": self.key, "label": self.label, "status": self.status,
                       "reason": self.reason, "texture": self.texture,
                       "geometry": self.geometry, "chamfer_cm": self.chamfer_cm,
                       "coverage": self.coverage, "train_seconds": self.train_seconds,
                       "infer_seconds": self.infer_seconds, "steps": self.steps})


def _clean(value: Any) -> Any:
    """JSON-safe: NaN and inf become None, NumPy scalars plain numbers."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ---------------------------------------------------------------------------------------------
# Windows and scoring
# ---------------------------------------------------------------------------------------------


def evaluation_windows(inc: IncompleteSet, n: int, *, size: int, seed: int
                       ) -> list[tuple[int, int, int]]:
    """Up to ``n`` distinct ``size x size`` windows, each centred (as far as the image allows)
    on a removed pixel drawn uniformly from all removed pixels. Returns (image, y, x)."""
    rng = np.random.default_rng([int(seed), 9])
    pixels = [np.argwhere(item.removed) for item in inc.items]
    counts = np.array([len(p) for p in pixels], dtype=np.float64)
    if counts.sum() == 0:
        return []
    out: list[tuple[int, int, int]] = []
    seen: set[tuple[int, int, int]] = set()
    for _ in range(20 * n):
        k = int(rng.choice(len(pixels), p=counts / counts.sum()))
        r, c = pixels[k][rng.integers(len(pixels[k]))]
        image = inc.items[k].original
        y = int(np.clip(r - size // 2, 0, image.height - size))
        x = int(np.clip(c - size // 2, 0, image.width - size))
        if (k, y, x) not in seen:
            seen.add((k, y, x))
            out.append((k, y, x))
            if len(out) == n:
                break
    return out


@dataclass
class _Truth:
    """What every method is scored against, computed once."""

    rgb: list[np.ndarray]  # (3, H, W) truth, 0 where never observed
    depth: list[np.ndarray]  # (H, W) normalised truth depth, 0 where never observed
    spans: list[tuple[float, float]]
    points: list[np.ndarray]  # removed truth, reprojected (M, 3) local metres
    windows: list[tuple[int, int, int]]
    size: int
    real_features: dict[str, np.ndarray] = field(default_factory=dict)


def _truth(inc: IncompleteSet, windows: list[tuple[int, int, int]], size: int) -> _Truth:
    from pirqa.mcop.reproject import reproject_arrays

    rgb, depth, spans, points = [], [], [], []
    for item in inc.items:
        image = item.original
        lo, hi = depth_range(image.depth, image.mask)
        rgb.append(np.where(image.mask[None], image.channels[:3], 0.0))
        depth.append(np.where(image.mask, normalise_depth(image.depth, lo, hi), 0.0))
        spans.append((lo, hi))
        points.append(reproject_arrays(image, item.removed)[0])
    return _Truth(rgb=rgb, depth=depth, spans=spans, points=points, windows=windows, size=size)


def _window_stack(images: Sequence[np.ndarray], windows, size: int) -> np.ndarray:
    out = []
    for k, y, x in windows:
        w = images[k][..., y:y + size, x:x + size]
        out.append(np.repeat(w[None], 3, axis=0) if w.ndim == 2 else w)
    return np.stack(out).astype(np.float32)


def score(inc: IncompleteSet, predictions: Sequence[Prediction], truth: _Truth,
          features: InceptionFeatures | None) -> dict[str, Any]:
    """Score one method's predictions (one per image of ``inc``) against the removed truth."""
    from pirqa.mcop.reproject import reproject_arrays

    sums = dict.fromkeys(("abs_rgb", "sq_rgb", "ssim_rgb", "abs_d", "sq_d", "ssim_d", "abs_m",
                          "bias_rgb", "spread_fill", "spread_truth"), 0.0)
    count, covered = 0, 0
    comp_rgb, comp_depth, per_image = [], [], []
    for k, (item, pred) in enumerate(zip(inc.items, predictions, strict=True)):
        removed, kept = item.removed, item.incomplete.mask
        channels = np.array(pred.channels, dtype=np.float64, copy=True)
        missing = removed & ~pred.covered  # removed pixels the method left empty
        if missing.any():
            channels[:DEPTH + 1][:, missing] = np.stack(
                [item.incomplete.channels[c][kept].mean() for c in range(DEPTH + 1)])[:, None]
        lo, hi = truth.spans[k]
        p_rgb = np.where(removed[None], np.clip(channels[:3], 0.0, 1.0), truth.rgb[k])
        p_d = np.where(removed, normalise_depth(channels[DEPTH], lo, hi), truth.depth[k])
        n = int(removed.sum())
        count += n
        covered += int((removed & pred.covered).sum())
        e_rgb = p_rgb[:, removed] - truth.rgb[k][:, removed]
        e_d = p_d[removed] - truth.depth[k][removed]
        sums["abs_rgb"] += float(np.abs(e_rgb).sum()) / 3
        sums["sq_rgb"] += float((e_rgb ** 2).sum()) / 3
        sums["abs_d"] += float(np.abs(e_d).sum())
        sums["sq_d"] += float((e_d ** 2).sum())
        sums["abs_m"] += float(np.abs(channels[DEPTH][removed]
                                      - item.original.depth[removed]).sum())
        sums["ssim_rgb"] += float(ssim_map(p_rgb, truth.rgb[k])[removed].sum())
        sums["bias_rgb"] += float(np.abs(e_rgb.mean(axis=1)).mean()) * 255.0 * n
        surface = item.original.mask  # neighbourhoods count only pixels with a surface
        sums["spread_fill"] += float(local_spread(p_rgb, surface)[removed].sum())
        sums["spread_truth"] += float(local_spread(truth.rgb[k], surface)[removed].sum())
        sums["ssim_d"] += float(ssim_map(p_d, truth.depth[k])[removed].sum())
        comp_rgb.append(p_rgb)
        comp_depth.append(p_d)
        done = removed & pred.covered
        image = item.original.with_channels(pred.channels.astype(np.float32), mask=done)
        pts = reproject_arrays(image, done)[0]
        per_image.append(chamfer(pts, truth.points[k]))
    texture = {"mae": sums["abs_rgb"] / count, "ssim": sums["ssim_rgb"] / count,
               "psnr": psnr_from_mse(sums["sq_rgb"] / count),
               "color_bias": sums["bias_rgb"] / count,  # /255, per image, pixel-weighted
               "spread_ratio": sums["spread_fill"] / max(sums["spread_truth"], 1e-9)}
    geometry = {"mae": sums["abs_d"] / count, "ssim": sums["ssim_d"] / count,
                "psnr": psnr_from_mse(sums["sq_d"] / count), "mae_m": sums["abs_m"] / count}
    if features is not None and truth.windows:
        for name, comp, out in (("rgb", comp_rgb, texture), ("depth", comp_depth, geometry)):
            real_images = truth.rgb if name == "rgb" else truth.depth
            if name not in truth.real_features:
                truth.real_features[name] = features(_window_stack(real_images, truth.windows,
                                                                   truth.size))
            fake = features(_window_stack(comp, truth.windows, truth.size))
            out["fid"] = fid(truth.real_features[name], fake)
    else:
        texture["fid"] = geometry["fid"] = float("nan")
    weights = np.array([len(t) for t in truth.points], dtype=np.float64)
    cd = {}
    for key in ("P", "C", "CD"):  # weighted by each image's removed truth points
        values = np.array([c[key] for c in per_image])
        ok = np.isfinite(values) & (weights > 0)
        cd[key] = 100.0 * float(np.average(values[ok], weights=weights[ok])) if ok.any() \
            else float("nan")
    return {"texture": texture, "geometry": geometry, "chamfer_cm": cd,
            "coverage": covered / max(count, 1)}


# ---------------------------------------------------------------------------------------------
# Running the methods
# ---------------------------------------------------------------------------------------------


def _complete_learned(generator, inc: IncompleteSet, tile: int | None) -> list[Prediction]:
    from pirqa.model import inpaint

    out = []
    for item in inc.items:
        channels = inpaint(generator, item.incomplete.channels, item.incomplete.mask, tile=tile)
        # scored with the guide's rotation, as `pirqa complete` and the classical fills are
        # (a model that bends its own rotation must not be judged on a different camera)
        channels[ROT] = item.incomplete.channels[ROT]
        out.append(Prediction(channels=channels, covered=item.removed.copy()))
    return out


def train_config(method: str, **overrides: Any):
    """The :class:`pirqa.train.TrainConfig` of a learned method (:data:`bl.LEARNED`)."""
    from pirqa.train import TrainConfig

    if method not in bl.LEARNED:
        raise PirqaInputError(f"{method!r} is not a learned method", source="method")
    if method == "ssii":
        return TrainConfig.for_method("ssii_patch", observation="mask", **overrides)
    return TrainConfig.for_method({"no_sim": "ours_no_sim"}.get(method, method), **overrides)


def _run_method(key: str, inc: IncompleteSet, *, steps: int, seed: int,
                train_overrides: dict[str, Any], model_dir: Path | None,
                given_model: str | os.PathLike | None, log: Callable[[str], None]
                ) -> tuple[list[Prediction], dict[str, Any]]:
    info: dict[str, Any] = {}
    if key in bl.LEARNED:
        from pirqa.train import train

        config = train_config(key, max_steps=steps, seed=seed,
                              checkpoint_every=max(steps, 1), log_every=max(steps // 4, 1),
                              **train_overrides)
        t = time.perf_counter()

        def train_log(record: dict[str, Any]) -> None:
            if "loss_g" in record:
                log(f"  {key}: step {record['step']}/{steps} loss_g {record['loss_g']:.3f}")

        result = train(config, inc.training_images(), resume=False, log=train_log,
                       out_dir=None if model_dir is None else model_dir / key)
        info["train_seconds"] = time.perf_counter() - t
        info["steps"] = result.step
        t = time.perf_counter()
        widths = [item.incomplete.width for item in inc.items]
        preds = _complete_learned(result.generator, inc, min(config.crop_width, min(widths)))
    elif key == "given":
        from pirqa.model import load_generator

        if given_model is None:
            raise PirqaInputError("the method 'given' needs a model file (--model)",
                                  source="method")
        generator = load_generator(given_model)
        t = time.perf_counter()
        preds = _complete_learned(generator, inc, train_overrides.get("crop_width", 256))
    elif key in bl.CLASSICAL:
        t = time.perf_counter()
        preds = [Prediction(channels=bl.classical_inpaint(item.incomplete.channels,
                                                          item.incomplete.mask, key),
                            covered=item.removed.copy()) for item in inc.items]
    elif key == "point":
        t = time.perf_counter()
        baseline = bl.PoissonBaseline(seed=seed)
        preds = []
        for item in inc.items:
            channels, hit = baseline(item.incomplete)
            preds.append(Prediction(channels=channels, covered=hit & item.removed))
    else:
        raise PirqaInputError(f"unknown method {key!r}", source="methods")
    info["infer_seconds"] = time.perf_counter() - t
    return preds, info


def parse_methods(text: str | Sequence[str] | None) -> list[str]:
    """``"ours,uair"`` -> ["ours", "uair"]; ``None`` or ``"all"`` -> every method."""
    if text is None:
        return list(DEFAULT_METHODS)
    names = text.split(",") if isinstance(text, str) else list(text)
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        return list(DEFAULT_METHODS)
    aliases = {"ours_no_sim": "no_sim", "navier_stokes": "ns", "p2c_lite": "point"}
    names = [aliases.get(n, n) for n in names]
    bad = [n for n in names if n not in bl.METHODS]
    if bad:
        raise PirqaInputError(f"unknown method(s) {', '.join(bad)}; choose from "
                              f"{', '.join(bl.METHODS)}", source="--methods")
    return list(dict.fromkeys(names))


def _feature_device(overrides: dict[str, Any] | None) -> str:
    import torch

    device = (overrides or {}).get("device")
    return device or ("cuda" if torch.cuda.is_available() else "cpu")


def machine_info() -> dict[str, Any]:
    import torch

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    device = "cuda: " + torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    return {"host": platform.node(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "device": device,
            "python": sys.version.split()[0], "torch": torch.__version__,
            "platform": platform.platform()}


def run_eval(images: Iterable[Any], methods: Sequence[str] | str | None = None, *,
             out_dir: str | os.PathLike, seed: int = 0, steps: int = DEFAULT_STEPS,
             window: int | None = None, n_windows: int = N_WINDOWS,
             stamps_per_image: int | None = None, train_overrides: dict[str, Any] | None = None,
             model: str | os.PathLike | None = None, command: str | None = None,
             save_models: bool = True, log: Callable[[str], None] | None = None
             ) -> dict[str, Any]:
    """Run the paper's protocol on ``images`` and write ``results.json`` / ``results.md``.

    Parameters
    ----------
    images : iterable of McopImage or (id, McopImage)
        Observed MCOP images of one height.
    methods : list or comma-separated str, optional
        Keys of :data:`pirqa.evaluation.baselines.METHODS` (default: all). The rest, and the
        paper's methods that are not reimplemented, are listed as "not run" with the reason.
    out_dir : path
    seed : int
        Seeds the incomplete set, the windows and every training run.
    steps : int
        Training iterations of each learned method (the same for all).
    window : int, optional
        Side of the stamped masks and the evaluation windows: 128 (the paper) when the
        images are at least 256 rows high, else half their height.
    n_windows : int
        Evaluation windows for FID (the paper: 500, the default here 20 to stay within
        minutes on a CPU; FID from few windows is biased upwards, compare methods only
        within one run); 0 skips FID.
    train_overrides : dict, optional
        TrainConfig fields for every learned method (e.g. ``generator``, ``batch_size``,
        ``crop_width``, ``device``).
    model : path, optional
        A trained generator to score as "Ours (given model)".
    command : str, optional
        The command line to record (default: ``sys.argv``).

    Returns
    -------
    dict
        What ``results.json`` holds.
    """
    started = time.time()
    log = log or (lambda message: print(message, file=sys.stderr, flush=True))
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise PirqaInputError("exists and is not a folder", source=str(out))
    chosen = parse_methods(methods)
    if model is not None:
        if not Path(model).is_file():
            raise PirqaInputError("model file not found", source=str(model))
        chosen.append("given")
    if steps < 0:
        raise PirqaInputError(f"steps must be >= 0, got {steps}", source="--steps")
    items = list(images)
    if not items:
        raise PirqaInputError("no images to evaluate on", source="images")
    heights = {(i if isinstance(i, McopImage) else i[1]).height for i in items}
    if len(heights) > 1 and any(m in bl.LEARNED for m in chosen):
        raise PirqaInputError(f"the images have several heights {sorted(heights)}: the "
                              "learned methods train one model per height; evaluate each "
                              "height separately (synthetic samples: pass --height-px)",
                              source="images")
    height = min(heights)
    if window is None:
        window = WINDOW if height >= 2 * WINDOW else max(8, height // 2)
    log(f"pirqa eval: {len(items)} images, {height} rows; stamping {window}-pixel masks")
    inc = make_incomplete_set(items, window=window, stamps_per_image=stamps_per_image,
                              seed=seed)
    windows = evaluation_windows(inc, n_windows, size=window, seed=seed)
    truth = _truth(inc, windows, window)
    features = InceptionFeatures(device=_feature_device(train_overrides)) if windows else None
    overrides = dict(train_overrides or {})
    model_dir = out / "models" if save_models else None

    results: dict[str, MethodResult] = {}
    for key in chosen:
        label = bl.LABELS[key]
        log(f"pirqa eval: {label}")
        try:
            preds, info = _run_method(key, inc, steps=steps, seed=seed,
                                      train_overrides=overrides, model_dir=model_dir,
                                      given_model=model, log=log)
        except PirqaInputError as exc:  # e.g. no patch bank window in these images
            results[key] = MethodResult(key, label, status="not run", reason=f"failed: {exc}")
            log(f"  {label}: not run ({exc})")
            continue
        scores = score(inc, preds, truth, features)
        results[key] = MethodResult(key, label, **scores, **info)
        t, g = scores["texture"], scores["geometry"]
        log(f"  texture MAE {t['mae']:.4f}  geometry MAE {g['mae']:.4f} "
            f"({g['mae_m'] * 100:.2f} cm)  CD {scores['chamfer_cm']['CD']:.2f} cm")
    for key in bl.ROW_ORDER:
        if key in results:
            continue
        reason = bl.NOT_RUN.get(key, "not selected with --methods")
        if key == "given":
            reason = "no trained model given (--model CKPT)"
        results[key] = MethodResult(key, bl.LABELS[key], status="not run", reason=reason)

    protocol = {
        **inc.summary(), "eval_windows": len(windows), "eval_windows_requested": n_windows,
        "window_size": window, "fid_size": FID_SIZE, "steps": steps, "seed": seed,
        "train_overrides": overrides, "height": height,
        "image_ids": [item.id for item in inc.items],
        "texture": "RGB in 0..1",
        "geometry": "depth normalised per image to 0..1 over the 1st..99th percentile of its "
                    "observed depths; mae_m in metres",
        "chamfer": "cm; per image between the reprojected prediction at the removed pixels "
                   "and the reprojected removed truth, averaged over images weighted by "
                   "their removed pixels",
        "given_model": None if model is None else str(model),
    }
    report = {
        "command": command or " ".join(sys.argv),
        "protocol": protocol, "machine": machine_info(),
        "seconds": time.time() - started,
        "methods": [results[k].to_dict() for k in bl.ROW_ORDER if k in results],
    }
    report = _clean(report)
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULTS_JSON).write_text(json.dumps(report, indent=1) + "\n")
    (out / RESULTS_MD).write_text(render_markdown(report))
    log(f"pirqa eval: wrote {out / RESULTS_MD} and {out / RESULTS_JSON}")
    return report


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------

_HIGHER_IS_BETTER = {"ssim", "psnr"}


def _fmt(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _field(part: str, key: str) -> Callable[[dict], float | None]:
    """``row[part][key]`` of a result row, or None."""
    return lambda row: row[part].get(key)


def _best(rows: list[dict[str, Any]], get: Callable[[dict], float | None], higher: bool
          ) -> float | None:
    values = [v for v in (get(r) for r in rows) if v is not None]
    if not values:
        return None
    return max(values) if higher else min(values)


def render_markdown(report: dict[str, Any]) -> str:
    """The paper's Table 1 (image metrics, texture and geometry) and Table 2 (Chamfer), in
    Markdown, best value of each column in bold, with the protocol and run details."""
    p, m = report["protocol"], report["machine"]
    rows = report["methods"]
    ran = [r for r in rows if r["status"] == "ok"]
    lines = ["# Pirqa evaluation (paper §4.2 protocol)", "",
             f"Command: `{report['command']}`", "",
             f"Seed {p['seed']}; {p['images']} images ({p['height']} rows), {p['stamps']} "
             f"stamped {p['window']}x{p['window']} masks of completeness "
             f"{p['completeness'][0]:.0%}..{p['completeness'][1]:.0%}, "
             f"{p['removed_pixels']:,} of {p['observed_pixels']:,} observed pixels removed; "
             f"{p['eval_windows']} evaluation windows of {p['window_size']} px "
             f"(FID at {p['fid_size']} px); {p['steps']} training steps per learned method "
             f"(same seed). Machine: {m['cpu']} ({m['cpu_count']} cores, {m['device']}), "
             f"torch {m['torch']}. Total {report['seconds']:.0f} s.", "",
             "Texture: RGB in 0..1. Geometry: depth normalised per image to 0..1 over the "
             "1st..99th percentile of its observed depths. All scores on the removed pixels "
             "only: MAE, SSIM (Gaussian 11x11) and PSNR pooled over every removed pixel; FID "
             f"over the evaluation windows (the paper uses {PAPER_WINDOWS}; with fewer, FID is "
             "biased upwards: compare methods within one run only); Chamfer per image, "
             "averaged with the images' removed pixels as weights.", ""]
    metrics = (("mae", "MAE↓", 3), ("ssim", "SSIM↑", 3), ("psnr", "PSNR↑", 2), ("fid", "FID↓", 2))
    lines += ["## Table 1: image-level metrics", "",
              "| Metric | Method | Texture | Geometry |", "|---|---|---|---|"]
    for key, name, digits in metrics:
        best = {part: _best(ran, _field(part, key), key in _HIGHER_IS_BETTER)
                for part in ("texture", "geometry")}
        for k, r in enumerate(rows):
            first = f"**{name}**" if k == 0 else ""
            if r["status"] != "ok":
                lines.append(f"| {first} | {r['label']} | not run | not run |")
                continue
            cells = []
            for part in ("texture", "geometry"):
                v = r[part].get(key)
                text = _fmt(v, digits)
                cells.append(f"**{text}**" if v is not None and v == best[part]
                             and len(ran) > 1 else text)
            lines.append(f"| {first} | {r['label']} | {cells[0]} | {cells[1]} |")
    lines += ["", "## Table 2: point-cloud metrics (cm)", "",
              "| Method | P↓ | C↓ | CD↓ |", "|---|---|---|---|"]
    best = {key: _best(ran, _field("chamfer_cm", key), False) for key in ("P", "C", "CD")}
    for r in rows:
        if r["status"] != "ok":
            lines.append(f"| {r['label']} — not run ({r['reason']}) | – | – | – |")
            continue
        cells = []
        for key in ("P", "C", "CD"):
            v = r["chamfer_cm"].get(key)
            text = _fmt(v, 2)
            cells.append(f"**{text}**" if v is not None and v == best[key] and len(ran) > 1
                         else text)
        lines.append(f"| {r['label']} | {' | '.join(cells)} |")
    lines += ["", "## Table 3: does the fill keep the site's colours and texture?", "",
              "Colour bias: |mean colour error| over the removed pixels, x255 (0 = the "
              "truth's mean colour). Spread ratio: colour standard deviation in 5x5 "
              "neighbourhoods of the removed pixels, fill over truth (1 = as varied as the "
              "stones; a flat fill is near 0).", "",
              "| Method | colour bias (/255) | spread ratio |", "|---|---|---|"]
    for r in rows:
        if r["status"] == "ok":
            lines.append(f"| {r['label']} | {_fmt(r['texture'].get('color_bias'), 1)} | "
                         f"{_fmt(r['texture'].get('spread_ratio'), 2)} |")
    lines += ["", "## Run details", "",
              "| Method | Status | Train s | Complete s | Steps | Coverage | Depth MAE (cm) |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["status"] != "ok":
            lines.append(f"| {r['label']} | not run ({r['reason']}) | | | | | |")
            continue
        mae_m = r["geometry"].get("mae_m")
        steps = "–" if r["steps"] is None else str(r["steps"])
        cm = _fmt(None if mae_m is None else 100 * mae_m, 2)
        lines.append(f"| {r['label']} | ok | {_fmt(r['train_seconds'], 1)} | "
                     f"{_fmt(r['infer_seconds'], 1)} | {steps} | {_fmt(r['coverage'], 3)} | "
                     f"{cm} |")
    lines += ["", "Coverage: fraction of the removed pixels the method predicted (the rest are "
              "scored with the image's mean). Best values in bold.", ""]
    return "\n".join(lines)


__all__ = ["DEFAULT_METHODS", "DEFAULT_STEPS", "N_WINDOWS", "PAPER_WINDOWS", "MethodResult",
           "Prediction", "evaluation_windows", "machine_info", "parse_methods", "render_markdown",
           "run_eval", "score", "train_config"]
