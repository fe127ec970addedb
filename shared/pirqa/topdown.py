"""The top-down view of a cloud: the highest point of each ground cell, as an image.

What a person draws a structure's footprint on. The grid is fixed by the cloud's bounds and a
largest side in pixels; points arrive in chunks (:meth:`TopDown.add`), so the memory is the
image's, whatever the number of points. Each cell shows the colour of its highest point as
captured, or a height ramp for a cloud without colours; empty cells are transparent.

Pixel ``(row, col)`` covers x in ``[x0 + col·cell, x0 + (col+1)·cell)`` and y in
``(y1 - (row+1)·cell, y1 - row·cell]``: row 0 is the north edge. :attr:`TopDownGrid.extent`
is the image's georeferenced box (x0, y0, x1, y1), which may reach past the cloud's by less
than a cell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pirqa.errors import PirqaInputError

POINTS_PER_CELL = 2.0


@dataclass(frozen=True)
class TopDownGrid:
    """Cells of side ``cell`` (world units), ``width`` × ``height`` of them, from the north-west
    corner (``x0``, ``y1``)."""

    x0: float
    y1: float
    cell: float
    width: int
    height: int

    @classmethod
    def around(cls, lo, hi, *, max_px: int = 1024, points: int | None = None) -> TopDownGrid:
        """The grid over the box ``lo``..``hi`` (x, y first) with at most ``max_px`` cells on its
        longer side; with ``points`` (how many will be drawn), cells no smaller than what
        holds about :data:`POINTS_PER_CELL` of them on average, so that a sparse cloud shows
        as a surface, not as dust."""
        if max_px < 1:
            raise PirqaInputError(f"a top-down view needs at least 1 pixel, got {max_px}",
                                  source="max_px")
        x0, y0, x1, y1 = float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or x1 < x0 or y1 < y0:
            raise PirqaInputError(f"the box {lo}..{hi} has no usable extent", source="bounds")
        span = max(x1 - x0, y1 - y0)
        cell = span / max_px if span > 0 else 1.0
        area = (x1 - x0) * (y1 - y0)
        if points and area > 0:
            cell = max(cell, math.sqrt(area * POINTS_PER_CELL / points))
        width = min(max_px, max(1, math.ceil((x1 - x0) / cell)))
        height = min(max_px, max(1, math.ceil((y1 - y0) / cell)))
        return cls(x0=x0, y1=y1, cell=cell, width=width, height=height)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the box the image covers."""
        return (self.x0, self.y1 - self.height * self.cell, self.x0 + self.width * self.cell,
                self.y1)

    def cells(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index (row · width + col) of each point; points on the far edges go to the
        last row or column."""
        col = np.clip(np.floor((x - self.x0) / self.cell), 0, self.width - 1).astype(np.int64)
        row = np.clip(np.floor((self.y1 - y) / self.cell), 0, self.height - 1).astype(np.int64)
        return row * self.width + col


class TopDown:
    """Accumulates chunks of points into the top-down view of ``grid``."""

    def __init__(self, grid: TopDownGrid) -> None:
        self.grid = grid
        n = grid.width * grid.height
        self.top = np.full(n, -np.inf)  # (n,) float64: the highest z seen in each cell
        self.rgb = np.zeros((n, 3), dtype=np.uint8)
        self.coloured = False
        self.points = 0

    def add(self, world: np.ndarray, colors: np.ndarray | None = None) -> None:
        """Take points ``world`` (m, 3) with optional ``colors`` (m, 3) in 0..1."""
        world = np.asarray(world, dtype=np.float64)
        if world.ndim != 2 or world.shape[1] != 3:
            raise ValueError(f"world must be (m, 3), got {world.shape}")
        if colors is not None and len(colors) != len(world):
            raise ValueError(f"colors must be ({len(world)}, 3), got {np.shape(colors)}")
        if not len(world):
            return
        self.points += len(world)
        cells = self.grid.cells(world[:, 0], world[:, 1])  # (m,)
        z = world[:, 2]
        np.maximum.at(self.top, cells, z)
        if colors is None:
            return
        self.coloured = True
        # the points that are now their cell's highest (ties: any one of them)
        won = z >= self.top[cells]
        self.rgb[cells[won]] = np.clip(np.rint(np.asarray(colors)[won] * 255), 0, 255)

    def image(self, *, fill_gaps: bool = True) -> np.ndarray:
        """The view as (height, width, 4) uint8 RGBA, empty cells transparent.

        With ``fill_gaps`` an empty cell between filled ones takes a filled neighbour's
        colour (one pass), so that a sparse cloud's thin walls show as lines, not dust.
        """
        g = self.grid
        filled = np.isfinite(self.top)
        if self.coloured:
            rgb = self.rgb.copy()
        else:
            rgb = _height_ramp(self.top, filled)
        flat = np.zeros((g.height * g.width, 4), dtype=np.uint8)
        flat[:, :3] = rgb
        flat[filled, 3] = 255
        rgba = flat.reshape(g.height, g.width, 4)
        if fill_gaps:
            rgba = _fill_gaps(rgba)
        return rgba

    def z_range(self) -> tuple[float, float] | None:
        filled = self.top[np.isfinite(self.top)]
        return (float(filled.min()), float(filled.max())) if len(filled) else None


def _height_ramp(top: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Low cells blue-grey, high cells sand (what the browser's own view uses)."""
    out = np.zeros((len(top), 3), dtype=np.uint8)
    if not filled.any():
        return out
    z = top[filled]
    t = (z - z.min()) / max(float(z.max() - z.min()), 1e-9)
    out[filled] = np.stack([60 + 180 * t, 90 + 120 * t, 140 - 60 * t], axis=1).astype(np.uint8)
    return out


def _fill_gaps(rgba: np.ndarray) -> np.ndarray:
    out = rgba.copy()
    empty = out[..., 3] == 0
    for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        src = np.roll(rgba, (dy, dx), axis=(0, 1))
        # np.roll wraps around: never take a neighbour from the opposite edge
        if dy:
            src[0 if dy > 0 else -1] = 0
        if dx:
            src[:, 0 if dx > 0 else -1] = 0
        take = empty & (src[..., 3] > 0)
        out[take] = src[take]
        empty &= ~take
    return out


def topdown_reference(world: np.ndarray, colors: np.ndarray | None,
                      grid: TopDownGrid) -> np.ndarray:
    """The slow, obvious version of :class:`TopDown` (a loop over points): the tests' oracle.
    Returns (height·width,) float64 of the highest z per cell."""
    top = np.full(grid.width * grid.height, -np.inf)
    for x, y, z in np.asarray(world, dtype=np.float64):
        col = min(max(int(math.floor((x - grid.x0) / grid.cell)), 0), grid.width - 1)
        row = min(max(int(math.floor((grid.y1 - y) / grid.cell)), 0), grid.height - 1)
        k = row * grid.width + col
        top[k] = max(top[k], z)
    return top


@dataclass(frozen=True)
class TopDownView:
    """A rendered view: ``rgba`` (height, width, 4) uint8 and what places it on the ground."""

    rgba: np.ndarray
    grid: TopDownGrid
    cloud_bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 of the points
    z_range: tuple[float, float] | None
    points: int  # points drawn (a COPC survey: those of the levels read)

    def meta(self) -> dict:
        """What a client needs to draw on the image, as JSON values."""
        g = self.grid
        return {"width": g.width, "height": g.height, "cell_size": g.cell,
                "extent": list(g.extent), "cloud_bounds": list(self.cloud_bounds),
                "z_range": list(self.z_range) if self.z_range else None,
                "points_drawn": self.points}


def render_topdown(lo, hi, chunks, *, max_px: int = 1024,
                   points: int | None = None) -> TopDownView:
    """The top-down view of the points ``chunks`` yields (each with ``world`` and ``colors``)
    over the box ``lo``..``hi``, at most ``max_px`` pixels on its longer side (fewer for a
    sparse cloud of ``points``: see :meth:`TopDownGrid.around`)."""
    grid = TopDownGrid.around(lo, hi, max_px=max_px, points=points)
    view = TopDown(grid)
    for chunk in chunks:
        view.add(chunk.world, chunk.colors)
    if view.points == 0:
        raise PirqaInputError("the cloud holds no points to draw", source="cloud")
    return TopDownView(rgba=view.image(), grid=grid,
                       cloud_bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                       z_range=view.z_range(), points=view.points)
