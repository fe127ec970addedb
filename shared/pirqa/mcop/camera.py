"""The slit camera of one MCOP column, as a turtle in the column's cross-section plane.

In-plane coordinates are ``(u, v)``: ``u`` along the column's outward normal (metres from the
base curve, positive on the camera's side), ``v`` the height above the column's ground.

The turtle starts at ``(start_u, pixel_size / 2)`` heading up (angle 0). For each row ``j`` it
records a camera at its position, looking along its heading turned a quarter turn towards the
structure, then moves ``pixel_size`` along the chord of its next turn and turns by
``rot[j]``::

    pos[j + 1] = pos[j] + p * dir(theta[j] + rot[j] / 2),   theta[j + 1] = theta[j] + rot[j]
    dir(t) = (-sin t, cos t),   view[j] = dir(theta[j] + pi / 2) = (-cos t, -sin t)

The guide places the turns: straight up to the expected top, a quarter arc over the near
edge, straight across the top, a quarter arc over the far edge, and straight down; the turns
sum to pi. :func:`replay` is the only definition :mod:`pirqa.mcop.reproject` needs; the
projection kernel uses the same shape in closed form (and the tests check they agree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from pirqa.errors import PirqaInputError


@dataclass(frozen=True)
class TurnShape:
    """The arcs of a guide turtle, shared by all columns of an image.

    Attributes
    ----------
    arc_rows : int
        Rows per quarter arc (K).
    radius : float
        Arc radius, chosen so that chords of one pixel size subtend ``pi / (2K)`` exactly.
    top_rows : int
        Straight rows across the top between the two arcs.
    """

    arc_rows: int
    radius: float
    top_rows: int

    @property
    def step(self) -> float:
        return math.pi / (2 * self.arc_rows)

    @property
    def turn_rows(self) -> int:
        """Rows from the first turn to the start of the descent."""
        return 2 * self.arc_rows + self.top_rows


def turn_shape(*, pixel_size: float, camera_distance: float, top_width: float) -> TurnShape:
    """Choose the arcs for a camera ``camera_distance`` from the faces and a top
    ``top_width`` wide (the distance between the near and far face)."""
    k = max(2, int(round(0.5 * math.pi * camera_distance / pixel_size)))
    step = math.pi / (2 * k)
    radius = pixel_size / (2 * math.sin(step / 2))
    top = max(0, int(round(top_width / pixel_size)))
    return TurnShape(arc_rows=k, radius=radius, top_rows=top)


def turn_rows_for_heights(heights: np.ndarray, *, pixel_size: float, height_px: int,
                          shape: TurnShape) -> np.ndarray:
    """Row of the first turn of each column, so the near arc is centred at the guide height.

    Heights that would push the turn past the image are clipped to the highest that fits.
    """
    last = height_px - 1 - shape.turn_rows
    if last < 0:
        raise PirqaInputError(
            f"an image {height_px} pixels high cannot hold the turn over the top "
            f"({shape.turn_rows} rows at this wall thickness); use a larger --height-px")
    rows = np.rint((np.asarray(heights, dtype=np.float64) - 0.5 * pixel_size) / pixel_size)
    return np.clip(np.nan_to_num(rows, nan=0.0), 0, last).astype(np.int64)


def rotation_channel(turn_rows: np.ndarray, *, height_px: int, shape: TurnShape,
                     out: np.ndarray | None = None) -> np.ndarray:
    """Return the (H, W) float32 rotation channel for columns turning at ``turn_rows``
    (written into ``out``, an (H, W) float32 array, when given).

    Every column sums to pi (to float32 rounding).
    """
    turn_rows = np.ascontiguousarray(turn_rows, dtype=np.int64)
    if out is None:
        out = np.zeros((height_px, len(turn_rows)), dtype=np.float32)
    else:
        out[...] = 0.0
    _fill_turns(out, turn_rows, shape.arc_rows, shape.top_rows, np.float32(shape.step))
    return out


@nb.njit(cache=True)
def _fill_turns(out, turn_rows, k, top, step):
    h = out.shape[0]
    for c in range(turn_rows.shape[0]):
        j0 = turn_rows[c]
        for j in range(max(j0, 0), min(j0 + k, h)):
            out[j, c] = step
        for j in range(max(j0 + k + top, 0), min(j0 + 2 * k + top, h)):
            out[j, c] = step


def replay(rot: np.ndarray, start_u: np.ndarray, pixel_size: float) -> tuple[np.ndarray, ...]:
    """Replay each column's turtle from its rotation channel.

    Parameters
    ----------
    rot : (H, W) float array
        Turn after each row, radians.
    start_u : (W,) float array
        The turtle's starting offset from the base curve.
    pixel_size : float

    Returns
    -------
    pos_u, pos_v, view_u, view_v : (H, W) float64 arrays
        Camera positions and unit view directions in each column's plane.
    """
    rot = np.asarray(rot, dtype=np.float64)
    height = rot.shape[0]
    theta = np.zeros_like(rot)
    np.cumsum(rot[:-1], axis=0, out=theta[1:])
    mid = theta + 0.5 * rot
    step_u = -pixel_size * np.sin(mid)
    step_v = pixel_size * np.cos(mid)
    pos_u = np.empty_like(rot)
    pos_v = np.empty_like(rot)
    pos_u[0] = np.asarray(start_u, dtype=np.float64)
    pos_v[0] = 0.5 * pixel_size
    if height > 1:
        pos_u[1:] = pos_u[0] + np.cumsum(step_u[:-1], axis=0)
        pos_v[1:] = pos_v[0] + np.cumsum(step_v[:-1], axis=0)
    return pos_u, pos_v, -np.cos(theta), -np.sin(theta)
