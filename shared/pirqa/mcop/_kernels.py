"""Numba kernels of the MCOP projection. Private: call them through pirqa.mcop.project."""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(inline="always", cache=True)
def _nearest_on_curve(x, y, grid, gx0, gy0, cell, vertices, cum, closed):
    """Arc length s and signed offset u (left positive) of (x, y) from the base curve.

    Returns s = -1 where the point is outside the lookup grid's reach.
    """
    ny, nx = grid.shape
    cx = int(math.floor((x - gx0) / cell))
    cy = int(math.floor((y - gy0) / cell))
    if cx < 0 or cy < 0 or cx >= nx or cy >= ny:
        return -1.0, 0.0
    k0 = grid[cy, cx]
    if k0 < 0:
        return -1.0, 0.0
    nseg = vertices.shape[0] - 1
    best = 1e300
    s_best = -1.0
    side = 0.0
    for dk in range(-3, 4):
        k = k0 + dk
        if closed:
            k = k % nseg
        elif k < 0 or k >= nseg:
            continue
        ax = vertices[k, 0]
        ay = vertices[k, 1]
        bx = vertices[k + 1, 0] - ax
        by = vertices[k + 1, 1] - ay
        qx = x - ax
        qy = y - ay
        l2 = bx * bx + by * by
        t = (qx * bx + qy * by) / l2 if l2 > 0 else 0.0
        if t < 0.0:
            t = 0.0
        elif t > 1.0:
            t = 1.0
        dx = qx - t * bx
        dy = qy - t * by
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
            s_best = cum[k] + t * (cum[k + 1] - cum[k])
            side = bx * qy - by * qx
    if closed and s_best >= cum[nseg]:
        s_best -= cum[nseg]  # the ring's end vertex is its start
    u = math.sqrt(best)
    if side < 0:
        u = -u
    return s_best, u


@nb.njit(cache=True)
def curve_coords(xyz, grid, gx0, gy0, cell, vertices, cum, closed):
    """(s, u) of every point; s = -1 outside reach."""
    n = xyz.shape[0]
    s = np.empty(n, dtype=np.float64)
    u = np.empty(n, dtype=np.float32)
    for i in range(n):
        si, ui = _nearest_on_curve(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), grid, gx0, gy0,
                                   cell, vertices, cum, closed)
        s[i] = si
        u[i] = ui
    return s, u


@nb.njit(inline="always", cache=True)
def _row_depth(u, v, j0, start_u, p, radius, arc_rows, top_rows, step):
    """Row and depth of the in-plane point (u, v) for a turtle turning at row j0."""
    vc = p * (j0 + 0.5)
    c1 = start_u - radius
    c2 = c1 - top_rows * p
    if v < vc:
        if c2 + 2 * p < u < c1 - 2 * p and v >= vc - min(radius, 0.1):
            # a top surface just below the guide: seen from above, not edge-on from the side
            t = int(math.floor((c1 - u) / p + 0.5))
            return j0 + arc_rows + t, vc + radius - v
        if u >= 0.5 * (c1 + c2):
            if v < 0.0:
                return -1, 0.0
            return int(v / p), start_u - u
        m = int(math.floor((vc - v) / p + 0.5))
        return j0 + 2 * arc_rows + top_rows + m, u - (c2 - radius)
    dv = v - vc
    if u >= c1:
        du = u - c1
        m = int(math.floor(math.atan2(dv, du) / step + 0.5))
        return j0 + m, radius - math.sqrt(du * du + dv * dv)
    if u > c2:
        t = int(math.floor((c1 - u) / p + 0.5))
        return j0 + arc_rows + t, vc + radius - v
    du = c2 - u
    m = int(math.floor(math.atan2(du, dv) / step + 0.5))
    return j0 + arc_rows + top_rows + m, radius - math.sqrt(du * du + dv * dv)


@nb.njit(cache=True)
def project_points(xyz, grid, gx0, gy0, cell, vertices, cum, closed, spacing, width,
                   ground, j0, start_u, p, radius, arc_rows, top_rows, step, height):
    """Z-buffer every point into both paths' columns.

    ``ground`` is per base column; ``j0`` and ``start_u`` are per image column (2 * width:
    path a then path b, path b's column c imaging base column width - 1 - c).

    Returns the (height, 2 * width) depth buffer (inf where empty) and the index of the
    point in each pixel (-1 where empty).
    """
    w2 = 2 * width
    depth = np.full((height, w2), np.inf, dtype=np.float32)
    index = np.full((height, w2), -1, dtype=np.int64)
    for i in range(xyz.shape[0]):
        s, u = _nearest_on_curve(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), grid, gx0, gy0,
                                 cell, vertices, cum, closed)
        if s < 0.0:
            continue
        c = int(s / spacing)
        if c >= width:
            c = width - 1
        v = np.float64(xyz[i, 2]) - ground[c]
        for side in range(2):
            if side == 0:
                col = c
                us = u
            else:
                col = w2 - 1 - c
                us = -u
            row, d = _row_depth(us, v, j0[col], start_u[col], p, radius, arc_rows, top_rows,
                                step)
            if row < 0 or row >= height or d <= 0.0:
                continue
            d32 = np.float32(d)
            if d32 < depth[row, col]:
                depth[row, col] = d32
                index[row, col] = i
    return depth, index
