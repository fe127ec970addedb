"""The patch bank ``D_w`` of paper §3.2: every ``w x w`` window that is almost fully known.

Self-supervision needs "real" examples, and in MCOP images of eroded walls the only complete
evidence is local: a random full image is mostly empty at the top. So the discriminator is
shown windows of the images with at least 95 % known pixels, drawn uniformly from all such
windows of all training images. This module finds them (an integral image of the mask, no loop
over windows), keeps the index compact (image, y, x) with each image's channel statistics,
serialises to bytes for the object store, samples uniformly (sharded across DDP ranks) and
grows incrementally: only images it has not seen are scanned.

A bank with ``window=128`` (:func:`large_window_bank`) supplies the held-out windows on which
evaluation masks are drawn.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pirqa.channels import DEPTH, MIN_DEPTH_STD, check_channels_mask
from pirqa.errors import PirqaInputError

FORMAT = "pirqa-patchbank"
VERSION = 1
MIN_KNOWN = 0.95


def window_for_height(height: int) -> int:
    """The paper's window: 64 for 256-row images, 96 for 384 rows (a quarter of the height)."""
    return {256: 64, 384: 96}.get(height, max(4, height // 4))


def known_windows(mask: np.ndarray, window: int, min_known: float = MIN_KNOWN,
                  stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Top-left corners of all ``window x window`` windows with ``>= min_known`` known pixels.

    Parameters
    ----------
    mask : (H, W) bool
        True where observed.
    window : int
        Window side in pixels.
    min_known : float
        Required fraction of known pixels (inclusive).
    stride : int
        Only corners on this grid (1 = every window).

    Returns
    -------
    ys, xs : (N,) int32
        Row and column of each window's top-left corner, sorted by row then column.
    """
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    if window > h or window > w:
        return np.zeros(0, np.int32), np.zeros(0, np.int32)
    integral = np.zeros((h + 1, w + 1), dtype=np.int32)
    integral[1:, 1:] = mask.cumsum(axis=0, dtype=np.int32).cumsum(axis=1, dtype=np.int32)
    k = window
    counts = integral[k:, k:] - integral[:-k, k:] - integral[k:, :-k] + integral[:-k, :-k]
    need = math.ceil(min_known * k * k - 1e-9)  # (H-k+1, W-k+1) counts vs. an integer bound
    ok = counts[::stride, ::stride] >= need
    ys, xs = np.nonzero(ok)
    return (ys * stride).astype(np.int32), (xs * stride).astype(np.int32)


def _as_item(item: Any) -> tuple[str, np.ndarray, np.ndarray]:
    """Accept ``(id, channels, mask)``, ``(id, McopImage)``."""
    if len(item) == 2:
        image_id, image = item
        return str(image_id), image.channels, image.mask
    image_id, channels, mask = item
    return str(image_id), channels, mask


@dataclass
class PatchBank:
    """Index of the almost-complete windows of a set of MCOP images.

    Attributes
    ----------
    window, min_known, stride
        What was indexed.
    image_ids : list of str
        Position ``k`` in this list is image index ``k`` below.
    image_shapes : (n_images, 2) int32
        (H, W) of each image.
    depth_mean, depth_std : (n_images,) float32
        Per-image depth standardisation (the same as :func:`pirqa.model.normalise_channels`).
    known_fraction : (n_images,) float32
    channel_sum, channel_sqsum : (n_images, 5) float64
        Sums over each image's known pixels, for the bank-wide :meth:`channel_stats`.
    known_count : (n_images,) int64
    image_index, ys, xs : (N,) int32
        One row per window: which image and its top-left corner.
    """

    window: int
    min_known: float = MIN_KNOWN
    stride: int = 1
    image_ids: list[str] = field(default_factory=list)
    image_shapes: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int32))
    depth_mean: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    depth_std: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    known_fraction: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    channel_sum: np.ndarray = field(default_factory=lambda: np.zeros((0, 5), np.float64))
    channel_sqsum: np.ndarray = field(default_factory=lambda: np.zeros((0, 5), np.float64))
    known_count: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    image_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    ys: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    xs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))

    def __post_init__(self) -> None:
        if self.window < 1 or self.stride < 1 or not 0.0 < self.min_known <= 1.0:
            raise PirqaInputError(f"bad patch bank parameters: window {self.window}, stride "
                                  f"{self.stride}, min_known {self.min_known}",
                                  source="patchbank")

    # ------------------------------------------------------------------ building

    @classmethod
    def build(cls, images: Iterable[Any], *, window: int, min_known: float = MIN_KNOWN,
              stride: int = 1) -> PatchBank:
        """Index ``images``: ``(id, channels, mask)`` triples or ``(id, McopImage)`` pairs."""
        bank = cls(window=window, min_known=min_known, stride=stride)
        bank.add_images(images)
        return bank

    def add_images(self, images: Iterable[Any]) -> int:
        """Scan the images whose id the bank does not hold yet; return the windows added."""
        known_ids = set(self.image_ids)
        new_rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        stats: list[Any] = []
        for item in images:
            image_id, channels, mask = _as_item(item)
            if image_id in known_ids:
                continue
            channels, mask = check_channels_mask(channels, mask)
            known_ids.add(image_id)
            k = len(self.image_ids) + len(stats)
            ys, xs = known_windows(mask, self.window, self.min_known, self.stride)
            new_rows.append((np.full(ys.shape, k, np.int32), ys, xs))
            stats.append((image_id, *_image_stats(channels, mask)))
        if not stats:
            return 0
        self.image_ids += [s[0] for s in stats]
        self.image_shapes = np.concatenate([self.image_shapes,
                                            np.array([s[1] for s in stats], np.int32)])
        for name, j, dtype in (("depth_mean", 2, np.float32), ("depth_std", 3, np.float32),
                               ("known_fraction", 4, np.float32), ("known_count", 7, np.int64)):
            setattr(self, name, np.concatenate([getattr(self, name),
                                                np.array([s[j] for s in stats], dtype)]))
        self.channel_sum = np.concatenate([self.channel_sum, np.stack([s[5] for s in stats])])
        self.channel_sqsum = np.concatenate([self.channel_sqsum,
                                             np.stack([s[6] for s in stats])])
        before = len(self)
        self.image_index = np.concatenate([self.image_index, *(r[0] for r in new_rows)])
        self.ys = np.concatenate([self.ys, *(r[1] for r in new_rows)])
        self.xs = np.concatenate([self.xs, *(r[2] for r in new_rows)])
        return len(self) - before

    # ------------------------------------------------------------------ queries

    def __len__(self) -> int:
        return int(self.image_index.shape[0])

    @property
    def n_images(self) -> int:
        return len(self.image_ids)

    def windows_of(self, image_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(ys, xs) of the windows of one image."""
        k = self.image_ids.index(image_id)
        sel = self.image_index == k
        return self.ys[sel], self.xs[sel]

    def sample(self, n: int, rng: np.random.Generator, *, rank: int = 0, world_size: int = 1
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw ``n`` windows uniformly (with replacement) from this rank's shard.

        Shards are the windows ``k`` with ``k % world_size == rank``, so DDP ranks draw from
        disjoint sets (like ``DistributedSampler``) and together cover the bank.

        Returns
        -------
        image_index, ys, xs : (n,) int arrays
        """
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world of size {world_size}")
        shard = (len(self) - rank + world_size - 1) // world_size
        if shard <= 0:
            raise PirqaInputError(f"the patch bank holds no {self.window}x{self.window} window "
                                  f"with {self.min_known:.0%} known pixels (for rank {rank}); "
                                  "add more complete images or use a smaller window",
                                  source="patchbank")
        k = rng.integers(0, shard, size=n) * world_size + rank
        return self.image_index[k], self.ys[k], self.xs[k]

    def sample_non_overlapping(self, n: int, rng: np.random.Generator, *,
                               max_tries: int | None = None
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Up to ``n`` windows, no two of which overlap (held-out evaluation windows)."""
        order = rng.permutation(len(self))[: max_tries or max(50 * n, 1000)]
        chosen: list[int] = []
        w = self.window
        for k in order:
            i, y, x = self.image_index[k], self.ys[k], self.xs[k]
            if all(self.image_index[c] != i or abs(int(self.ys[c]) - int(y)) >= w
                   or abs(int(self.xs[c]) - int(x)) >= w for c in chosen):
                chosen.append(int(k))
                if len(chosen) == n:
                    break
        sel = np.array(chosen, dtype=np.int64)
        return self.image_index[sel], self.ys[sel], self.xs[sel]

    def channel_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation of each channel over all known pixels, (5,) each."""
        count = max(int(self.known_count.sum()), 1)
        mean = self.channel_sum.sum(axis=0) / count
        var = np.maximum(self.channel_sqsum.sum(axis=0) / count - mean ** 2, 0.0)
        return mean, np.sqrt(var)

    # ------------------------------------------------------------------ bytes

    def to_bytes(self) -> bytes:
        """A compressed ``.npz`` (the service layer puts it in the object store)."""
        meta = {"format": FORMAT, "version": VERSION, "window": self.window,
                "min_known": self.min_known, "stride": self.stride,
                "image_ids": self.image_ids}
        buf = io.BytesIO()
        np.savez_compressed(
            buf, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            image_shapes=self.image_shapes, depth_mean=self.depth_mean,
            depth_std=self.depth_std, known_fraction=self.known_fraction,
            channel_sum=self.channel_sum, channel_sqsum=self.channel_sqsum,
            known_count=self.known_count,
            image_index=self.image_index, ys=self.ys.astype(np.uint16), xs=self.xs)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> PatchBank:
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            meta = json.loads(bytes(z["meta"]).decode())
        except (OSError, ValueError, KeyError) as exc:
            raise PirqaInputError(f"not a patch bank file: {exc}", source="patchbank") from exc
        if meta.get("format") != FORMAT:
            raise PirqaInputError("not a patch bank file", source="patchbank")
        return cls(window=int(meta["window"]), min_known=float(meta["min_known"]),
                   stride=int(meta["stride"]), image_ids=list(meta["image_ids"]),
                   image_shapes=z["image_shapes"], depth_mean=z["depth_mean"],
                   depth_std=z["depth_std"], known_fraction=z["known_fraction"],
                   channel_sum=z["channel_sum"], channel_sqsum=z["channel_sqsum"],
                   known_count=z["known_count"], image_index=z["image_index"],
                   ys=z["ys"].astype(np.int32), xs=z["xs"].astype(np.int32))


def _image_stats(channels: np.ndarray, mask: np.ndarray) -> tuple:
    h, w = mask.shape
    known = mask & np.isfinite(channels[DEPTH])
    values = channels[:, known].astype(np.float64)  # (5, n_known)
    depth = values[DEPTH]
    mean = float(depth.mean()) if depth.size else 0.0
    std = max(float(depth.std()), MIN_DEPTH_STD) if depth.size else MIN_DEPTH_STD
    return ((h, w), mean, std, float(known.mean()), values.sum(axis=1),
            (values ** 2).sum(axis=1), int(known.sum()))


def large_window_bank(images: Iterable[Any], *, window: int = 128,
                      min_known: float = MIN_KNOWN, stride: int = 8) -> PatchBank:
    """A bank of large, almost-complete windows: where evaluation masks are drawn.

    Synthetic holes punched into such a window have a ground truth (the pixels were
    observed), so the masked-region error of a model can be measured on the data itself.
    A coarse corner grid (``stride``) is plenty for picking evaluation windows.
    """
    return PatchBank.build(images, window=window, min_known=min_known, stride=stride)
