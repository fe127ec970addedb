"""The in-memory point cloud every part of Pirqa passes around."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pirqa.errors import PirqaInputError


@dataclass
class PointCloud:
    """Points around a local origin, with the source's georeferencing kept.

    Attributes
    ----------
    xyz : (N, 3) float32
        Coordinates in metres relative to ``origin``.
    origin : (3,) float64
        The local origin; world coordinates are ``xyz + origin``.
    colors : (N, 3) float32 in [0, 1], or None
    crs : str or None
        The coordinate reference system as WKT (or an ``EPSG:n`` string), if the source had one.
    scale : (3,) float64 or None
        The source's quantisation step (LAS scale), so writing back out keeps the same grid.
    las_offset : (3,) float64 or None
        The source's LAS offset, kept so a written LAS overlays the original exactly.
    extra : dict of str -> (N,) array
        Per-point attributes: ``shadow`` (bool), ``synthesised`` (uint8), ``classification``...
    """

    xyz: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    colors: np.ndarray | None = None
    crs: str | None = None
    scale: np.ndarray | None = None
    las_offset: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float32)
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise PirqaInputError(f"points must be an (N, 3) array, got shape {self.xyz.shape}")
        n = len(self.xyz)
        if self.colors is not None:
            self.colors = np.ascontiguousarray(self.colors, dtype=np.float32)
            if self.colors.shape != (n, 3):
                raise PirqaInputError(
                    f"colours must be an ({n}, 3) array, got shape {self.colors.shape}")
        for name, values in self.extra.items():
            if len(values) != n:
                raise PirqaInputError(f"per-point attribute {name!r} has {len(values)} values "
                                      f"for {n} points")

    def __len__(self) -> int:
        return len(self.xyz)

    def world(self) -> np.ndarray:
        """Return the (N, 3) float64 coordinates in the source's CRS."""
        return self.xyz.astype(np.float64) + self.origin

    @classmethod
    def from_world(cls, world: np.ndarray, **kwargs) -> PointCloud:
        """Build a cloud from float64 world coordinates, choosing a local origin.

        The origin is the minimum corner rounded down to a metre, so float32 local
        coordinates keep sub-millimetre precision over several kilometres.
        """
        world = np.asarray(world, dtype=np.float64)
        if world.ndim != 2 or world.shape[1] != 3:
            raise PirqaInputError(f"points must be an (N, 3) array, got shape {world.shape}")
        origin = np.floor(world.min(axis=0)) if len(world) else np.zeros(3)
        return cls(xyz=(world - origin).astype(np.float32), origin=origin, **kwargs)

    def subset(self, index: np.ndarray) -> PointCloud:
        """Return the points selected by a boolean mask or an index array."""
        return PointCloud(
            xyz=self.xyz[index], origin=self.origin.copy(),
            colors=None if self.colors is None else self.colors[index],
            crs=self.crs, scale=self.scale, las_offset=self.las_offset,
            extra={k: v[index] for k, v in self.extra.items()},
        )


def outside_survey(box, survey) -> str | None:
    """Why ``box`` misses ``survey`` (both x0, y0, x1, y1), or None when they meet: the same
    words for ``pirqa project|complete``, a failed job and the API's 422."""
    x0, y0, x1, y1 = (float(v) for v in box)
    sx0, sy0, sx1, sy1 = (float(v) for v in survey)
    if x1 >= sx0 and x0 <= sx1 and y1 >= sy0 and y0 <= sy1:
        return None
    return (f"x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f} lie outside the survey (x "
            f"{sx0:.2f}..{sx1:.2f}, y {sy0:.2f}..{sy1:.2f}); check that the footprint and the "
            "survey use the same CRS")
