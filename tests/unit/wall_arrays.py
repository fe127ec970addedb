"""Synthetic MCOP-like arrays of eroded brick walls, for the model and training tests.

Row 0 is the ground; each column is known from the ground up to an eroded, ragged height,
with a few dropouts, and missing above (as the paper's Mawchu Llacta walls are).
"""

from __future__ import annotations

import numpy as np


def wall_image(h: int, w: int, seed: int = 0, *, known_top: float = 0.7,
               dropout: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """(channels (5, H, W) float32, mask (H, W) bool) of a brick wall."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    brick_h, brick_w = 6, 12
    row = yy // brick_h
    col = (xx + (row % 2) * (brick_w // 2)) // brick_w
    brick_id = row * 10_000 + col
    _, inverse = np.unique(brick_id, return_inverse=True)
    tint = rng.uniform(-0.08, 0.08, size=(inverse.max() + 1, 3))
    mortar = ((yy % brick_h) == 0) | (((xx + (row % 2) * (brick_w // 2)) % brick_w) == 0)
    ch = np.zeros((5, h, w), np.float32)
    base = np.array([0.55, 0.35, 0.25])[:, None, None]
    ch[:3] = base + tint[inverse.reshape(h, w)].transpose(2, 0, 1)
    ch[:3][:, mortar] = 0.7
    ch[:3] += rng.normal(0, 0.01, size=(3, h, w))
    ch[:3] = np.clip(ch[:3], 0, 1)
    ch[3] = 2.0 + 0.002 * yy + np.where(mortar, 0.01, 0.0)
    turn = int(0.8 * h)
    ch[4, turn:turn + 4] = np.pi / 4  # the column turns by pi near the wall top
    smooth = np.convolve(rng.normal(0, 1, w + 20), np.ones(21) / 21, mode="valid")[:w]
    top = np.clip(known_top * h + 0.15 * h * smooth / (np.abs(smooth).max() + 1e-9), 4, h)
    mask = (yy < top[None, :]) & (rng.random((h, w)) >= dropout)
    ch[3][~mask] = np.inf
    return ch, mask


def wall_mcop(h: int, w: int, seed: int = 0):
    """A :class:`pirqa.mcop.McopImage` around :func:`wall_image` with a straight camera path."""
    from pirqa.mcop import McopImage, PathLayout
    from pirqa.mcop.camera import TurnShape

    channels, mask = wall_image(h, w, seed)
    xs = np.arange(w) * 0.02
    return McopImage(
        channels=channels, mask=mask, pixel_size=0.02, column_spacing=0.02,
        centers=np.stack([xs, np.zeros(w)], 1), normals=np.tile([0.0, -1.0], (w, 1)),
        ground=np.zeros(w), guide=np.full(w, 0.8 * h * 0.02), start_u=np.full(w, 0.5),
        turn=TurnShape(arc_rows=2, radius=0.0255, top_rows=0),
        paths=(PathLayout(name="outer", start=0, width=w, closed=False),),
        origin=np.zeros(3))
