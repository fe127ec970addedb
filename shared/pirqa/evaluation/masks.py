"""The "incomplete" set of the paper's protocol (§4.2, Fig. 7).

There is no ground truth for eroded structures, so pixels that *were* observed are removed
and the methods are scored on them. Following the paper, the removal stamps masks from
``D_128``: ``w x w`` windows (``w = 128``) of the image set's own masks whose completeness
(known fraction) lies between 20 % and 80 %, so the holes have the shapes real missing data
has. Each stamp is a window of *another* image's mask (of the same image when there is only
one), put at a random position of the target where at least half the window is observed;
the target loses the observed pixels that the stamp marks missing. Stamps on one image do
not overlap. Everything is drawn from one seed: the same images and seed give the same set.

The removed pixels are erased from the incomplete images (colour 0, depth +inf, mask off), so
no method can see them; the originals keep them as the ground truth.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pirqa.errors import PirqaInputError
from pirqa.mcop.image import DEPTH, RGB, McopImage
from pirqa.patchbank import known_windows

WINDOW = 128  # the paper's D_128
COMPLETENESS = (0.2, 0.8)
MIN_TARGET_KNOWN = 0.5  # a stamp goes where at least this much of the window is observed


@dataclass(frozen=True)
class Stamp:
    """One stamped mask: target window ``[y, y + w) x [x, x + w)`` of image ``image``, the
    mask taken from window ``(sy, sx)`` of image ``source``; ``removed`` pixels lost."""

    image: int
    y: int
    x: int
    source: int
    sy: int
    sx: int
    completeness: float  # known fraction of the stamped mask window
    removed: int


@dataclass
class IncompleteImage:
    """An observed image, its incomplete version and what was removed."""

    id: str
    original: McopImage
    incomplete: McopImage  # removed pixels erased: mask off, colour 0, depth +inf
    removed: np.ndarray  # (H, W) bool: observed in ``original``, hidden in ``incomplete``
    stamps: list[Stamp]


@dataclass
class IncompleteSet:
    """The evaluation set: every image with its removed pixels, and how it was drawn."""

    items: list[IncompleteImage]
    window: int
    completeness: tuple[float, float]
    seed: int

    @property
    def n_removed(self) -> int:
        return int(sum(int(i.removed.sum()) for i in self.items))

    def training_images(self) -> list[tuple[str, McopImage]]:
        """What the learned methods train on: the incomplete images only."""
        return [(i.id, i.incomplete) for i in self.items]

    def summary(self) -> dict[str, Any]:
        return {
            "window": self.window, "completeness": list(self.completeness), "seed": self.seed,
            "images": len(self.items), "stamps": sum(len(i.stamps) for i in self.items),
            "removed_pixels": self.n_removed,
            "observed_pixels": int(sum(int(i.original.mask.sum()) for i in self.items)),
        }


def _window_counts(mask: np.ndarray, window: int) -> np.ndarray:
    """Known pixels of every ``window x window`` window, ``(H - w + 1, W - w + 1)``."""
    h, w = mask.shape
    integral = np.zeros((h + 1, w + 1), dtype=np.int64)
    integral[1:, 1:] = mask.cumsum(axis=0, dtype=np.int64).cumsum(axis=1, dtype=np.int64)
    k = window
    return integral[k:, k:] - integral[:-k, k:] - integral[k:, :-k] + integral[:-k, :-k]


def mask_windows(masks: Sequence[np.ndarray], *, window: int = WINDOW,
                 completeness: tuple[float, float] = COMPLETENESS, stride: int = 8
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mask bank: every window (on a ``stride`` grid) with completeness in range.

    Parameters
    ----------
    masks : sequence of (H, W) bool
    window : int
    completeness : (lo, hi)
        Inclusive bounds on the window's known fraction.
    stride : int

    Returns
    -------
    image_index, ys, xs : (N,) int64
        Which mask and the window's top-left corner.
    """
    lo, hi = completeness
    if not 0.0 <= lo <= hi <= 1.0:
        raise PirqaInputError(f"completeness bounds must satisfy 0 <= lo <= hi <= 1, got "
                              f"{completeness}", source="completeness")
    area = window * window
    need_lo, need_hi = math.ceil(lo * area - 1e-9), math.floor(hi * area + 1e-9)
    idx, ys, xs = [], [], []
    for k, mask in enumerate(masks):
        if window > mask.shape[0] or window > mask.shape[1]:
            continue
        counts = _window_counts(np.asarray(mask, dtype=bool), window)[::stride, ::stride]
        y, x = np.nonzero((counts >= need_lo) & (counts <= need_hi))
        idx.append(np.full(y.shape, k, np.int64))
        ys.append(y.astype(np.int64) * stride)
        xs.append(x.astype(np.int64) * stride)
    if not idx:
        return (np.zeros(0, np.int64),) * 3
    return np.concatenate(idx), np.concatenate(ys), np.concatenate(xs)


def erase(image: McopImage, removed: np.ndarray) -> McopImage:
    """A copy of ``image`` whose ``removed`` pixels are unobserved (colour 0, depth +inf)."""
    channels = image.channels.copy()
    channels[RGB][:, removed] = 0.0
    channels[DEPTH][removed] = np.inf
    shadow = None if image.shadow is None else image.shadow & ~removed
    return dataclasses.replace(image, channels=channels, mask=image.mask & ~removed,
                               shadow=shadow)


def _as_items(images: Iterable[Any]) -> list[tuple[str, McopImage]]:
    items = []
    for k, item in enumerate(images):
        if isinstance(item, McopImage):
            items.append((f"image{k}", item))
        else:
            image_id, image = item
            if not isinstance(image, McopImage):
                raise PirqaInputError("evaluation images must be McopImage objects (the "
                                      "Chamfer distance reprojects them)", source="images")
            items.append((str(image_id), image))
    if not items:
        raise PirqaInputError("no images to evaluate on", source="images")
    if len({i for i, _ in items}) != len(items):
        raise PirqaInputError("image ids must be unique", source="images")
    return items


def make_incomplete_set(images: Iterable[Any], *, window: int = WINDOW,
                        completeness: tuple[float, float] = COMPLETENESS,
                        stamps_per_image: int | None = None, seed: int = 0, stride: int = 8,
                        min_target_known: float = MIN_TARGET_KNOWN) -> IncompleteSet:
    """Build the incomplete set from observed MCOP images.

    Parameters
    ----------
    images : iterable of McopImage or (id, McopImage)
    window : int
        Side of the stamped masks (the paper's 128); must fit every image.
    completeness : (lo, hi)
        Known fraction of the stamped mask windows (the paper's 20 %..80 %).
    stamps_per_image : int, optional
        Default: one per ``2 w^2`` observed pixels, at least one; fewer where no
        non-overlapping position is left.
    seed : int
    stride : int
        Grid of candidate mask windows and positions.
    min_target_known : float
        A stamp only goes where at least this fraction of the target window is observed
        (anywhere with an observed pixel when no such window exists).

    Returns
    -------
    IncompleteSet
    """
    items = _as_items(images)
    window = int(window)
    for image_id, image in items:
        if window < 4 or window > image.height or window > image.width:
            raise PirqaInputError(f"the {window}-pixel mask window does not fit image "
                                  f"{image_id!r} ({image.height} x {image.width}); use a "
                                  "smaller window", source="window")
    masks = [image.mask for _, image in items]
    bank = mask_windows(masks, window=window, completeness=completeness, stride=stride)
    if len(bank[0]) == 0:
        raise PirqaInputError(f"no {window} x {window} window of these images' masks has a "
                              f"completeness in {completeness[0]:.0%}..{completeness[1]:.0%}",
                              source="images")
    rng = np.random.default_rng([int(seed), 5])
    out = []
    for k, (image_id, image) in enumerate(items):
        mask = image.mask
        n = stamps_per_image or max(1, int(mask.sum()) // (2 * window * window))
        ys, xs = known_windows(mask, window, min_target_known, stride)
        if len(ys) == 0:  # a sparse image: anywhere with something to remove
            ys, xs = known_windows(mask, window, 1.0 / (window * window), stride)
        others = np.flatnonzero(bank[0] != k)
        pool = others if len(others) else np.arange(len(bank[0]))
        removed = np.zeros_like(mask)
        stamps: list[Stamp] = []
        for p in rng.permutation(len(ys)):
            y, x = int(ys[p]), int(xs[p])
            if any(abs(s.y - y) < window and abs(s.x - x) < window for s in stamps):
                continue
            b = int(pool[rng.integers(len(pool))])
            src, sy, sx = int(bank[0][b]), int(bank[1][b]), int(bank[2][b])
            stamp = masks[src][sy:sy + window, sx:sx + window]
            lost = mask[y:y + window, x:x + window] & ~stamp
            removed[y:y + window, x:x + window] |= lost
            stamps.append(Stamp(image=k, y=y, x=x, source=src, sy=sy, sx=sx,
                                completeness=float(stamp.mean()), removed=int(lost.sum())))
            if len(stamps) == n:
                break
        if not removed.any():
            raise PirqaInputError(f"no observed pixel of image {image_id!r} could be removed",
                                  source="images")
        if not (mask & ~removed).any():
            raise PirqaInputError(f"the stamps removed every observed pixel of {image_id!r}",
                                  source="images")
        out.append(IncompleteImage(id=image_id, original=image, incomplete=erase(image, removed),
                                   removed=removed, stamps=stamps))
    lo, hi = completeness
    return IncompleteSet(items=out, window=window, completeness=(float(lo), float(hi)),
                         seed=int(seed))


__all__ = ["COMPLETENESS", "WINDOW", "IncompleteImage", "IncompleteSet", "Stamp", "erase",
           "make_incomplete_set", "mask_windows"]
