"""PNG previews of an MCOP image: colour, depth, rotation and mask. Cheap and always made."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from pirqa.mcop.image import McopImage

PREVIEWS = ("color", "depth", "rotation", "mask")


# PNG zlib level for previews and pictures: level 1 writes them about 5x faster than
# Pillow's default 6, for files about a third larger
PNG_LEVEL = 1
_RAMP_STEPS = 1024


def _ramp_table() -> np.ndarray:
    x = np.linspace(0.0, 1.0, _RAMP_STEPS)[:, None]
    lo = np.array([0.10, 0.05, 0.35])
    mid = np.array([0.15, 0.60, 0.55])
    hi = np.array([0.98, 0.90, 0.15])
    rgb = np.where(x < 0.5, lo + (mid - lo) * (x / 0.5), mid + (hi - mid) * ((x - 0.5) / 0.5))
    return (rgb * 255).astype(np.uint8)


_RAMP = _ramp_table()


def _ramp(x: np.ndarray) -> np.ndarray:
    """Map 0..1 to a dark-blue -> yellow ramp (readable in print and for colour-blind readers),
    by a table of 1024 steps (a tenth of the time of evaluating the ramp per pixel)."""
    index = np.rint(np.clip(np.nan_to_num(x, nan=0.0), 0.0, 1.0) * (_RAMP_STEPS - 1))
    return _RAMP[index.astype(np.intp)]


def preview_arrays(image: McopImage) -> dict[str, np.ndarray]:
    """Return (H, W, 3) or (H, W) uint8 arrays, top row of the image at the top of the picture.

    Row 0 of an MCOP image is the ground, so the pictures are flipped vertically.
    """
    mask = image.mask
    out: dict[str, np.ndarray] = {}
    rgb = np.moveaxis(np.clip(image.rgb, 0, 1), 0, -1)
    color = (rgb * 255).astype(np.uint8)
    color[~mask] = (255, 0, 255)  # missing pixels in magenta: impossible to mistake for stone
    out["color"] = color
    depth = np.where(mask & np.isfinite(image.depth), image.depth, np.nan)
    if np.isfinite(depth).any():
        lo, hi = np.nanpercentile(depth, [1, 99])
        norm = (depth - lo) / max(hi - lo, 1e-6)
    else:
        norm = np.zeros_like(depth)
    dimg = _ramp(np.nan_to_num(norm, nan=0.0))
    dimg[~mask] = 0
    out["depth"] = dimg
    rot = image.rotation
    out["rotation"] = _ramp(rot / max(float(rot.max()), 1e-6))
    out["mask"] = np.where(mask, 255, 0).astype(np.uint8)
    return {k: np.ascontiguousarray(v[::-1]) for k, v in out.items()}


def write_previews(image: McopImage, out_dir: str | Path, *, prefix: str = "") -> list[Path]:
    """Write ``color.png``, ``depth.png``, ``rotation.png`` and ``mask.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, arr in preview_arrays(image).items():
        path = out_dir / f"{prefix}{name}.png"
        Image.fromarray(arr).save(path, optimize=False, compress_level=PNG_LEVEL)
        paths.append(path)
    return paths
