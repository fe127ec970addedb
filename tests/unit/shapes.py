"""Hand-made structures the synthetic generator never makes, for MCOP round-trip tests."""

from __future__ import annotations

import numpy as np

from pirqa.cloud import PointCloud


def _grid(a: float, b: float, step: float) -> np.ndarray:
    n = max(2, int(round((b - a) / step)) + 1)
    return np.linspace(a, b, n)


def wall_along_curve(centre: np.ndarray, *, thickness: float, height, step: float = 0.02,
                     seed: int = 0, origin=(500000.0, 8600000.0, 3200.0)) -> PointCloud:
    """Sample both faces and the top of a wall whose centre line is the polyline ``centre``.

    ``height`` is a number or a function of the arc length along the centre line (a sloped
    or stepped top). Points are jittered by a quarter step and coloured by position.
    """
    rng = np.random.default_rng(seed)
    seg = np.diff(centre, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
    s = _grid(0.0, cum[-1], step)
    x = np.interp(s, cum, centre[:, 0])
    y = np.interp(s, cum, centre[:, 1])
    tangent = np.gradient(np.stack([x, y], 1), axis=0)
    tangent /= np.hypot(*tangent.T)[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    h = np.full_like(s, height) if np.isscalar(height) else np.asarray(height(s))
    pts = []
    for side in (-1.0, 1.0):
        for i in range(len(s)):
            z = np.arange(0.0, h[i], step)
            base = np.array([x[i], y[i]]) + side * 0.5 * thickness * normal[i]
            pts.append(np.column_stack([np.repeat(base[None], len(z), 0), z]))
    for i in range(len(s)):
        w = _grid(-0.5 * thickness, 0.5 * thickness, step)
        xy = np.array([x[i], y[i]]) + w[:, None] * normal[i]
        pts.append(np.column_stack([xy, np.full(len(w), h[i])]))
    local = np.concatenate(pts)
    local[:, :3] += rng.uniform(-step / 4, step / 4, size=local.shape)
    colors = np.clip(0.4 + 0.3 * np.sin(local * 7.0), 0, 1)
    return PointCloud(xyz=local.astype(np.float32), origin=np.asarray(origin), colors=colors,
                      crs="EPSG:32718")


def footprint_for(centre: np.ndarray, origin, *, closed: bool = False, **props) -> dict:
    coords = (centre + np.asarray(origin)[:2]).tolist()
    if closed:
        geom = {"type": "Polygon", "coordinates": [coords + [coords[0]]]}
    else:
        geom = {"type": "LineString", "coordinates": coords}
    return {"type": "FeatureCollection",
            "features": [{"type": "Feature", "geometry": geom, "properties": props}]}
