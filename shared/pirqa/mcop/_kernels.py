"""Numba kernels of the MCOP projection. Private: call them through pirqa.mcop.project.

The ground-plane lookup stores, for each raster cell near the base curve, the index of the
curve segment nearest to it; a point then searches that segment and two either side for
its nearest position on the curve, which is exact except in the rare cells where the
nearest segment lies further along (deep inside a corner's fan).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(inline="always", cache=True)
def _segment_d2(x, y, vertices, k):
    """Squared distance from (x, y) to segment k, and the clamped parameter t."""
    ax = vertices[k, 0]
    ay = vertices[k, 1]
    bx = vertices[k + 1, 0] - ax
    by = vertices[k + 1, 1] - ay
    qx = x - ax
    qy = y - ay
    t = (qx * bx + qy * by) / (bx * bx + by * by)
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    dx = qx - t * bx
    dy = qy - t * by
    return dx * dx + dy * dy, t, bx * qy - by * qx


@nb.njit(inline="always", cache=True)
def _curve_position(x, y, grid, gx0, gy0, inv_cell, vertices, cum, closed, length):
    """Arc length s (-1 outside the lookup's reach) and signed offset u (left positive).

    Starts at the lookup cell's segment and walks along the curve while the distance
    drops (a few steps at most, more only deep inside a corner's fan).
    """
    ny, nx = grid.shape
    cx = int(math.floor((x - gx0) * inv_cell))
    cy = int(math.floor((y - gy0) * inv_cell))
    if cx < 0 or cy < 0 or cx >= nx or cy >= ny:
        return -1.0, 0.0
    k = grid[cy, cx]
    if k < 0:
        return -1.0, 0.0
    nseg = vertices.shape[0] - 1
    best, t, side = _segment_d2(x, y, vertices, k)
    for direction in (-1, 1):
        for _ in range(nseg):
            kk = k + direction
            if closed:
                kk = kk % nseg
            elif kk < 0 or kk >= nseg:
                break
            d2, tt, ss = _segment_d2(x, y, vertices, kk)
            if d2 < best:
                best, t, side, k = d2, tt, ss, kk
            else:
                break
    s = cum[k] + t * (cum[k + 1] - cum[k])
    if closed and s >= length:
        s -= length  # the ring's end vertex is its start
    u = math.sqrt(best)
    if side < 0:
        u = -u
    return s, u


@nb.njit(cache=True)
def curve_coords(xyz, grid, gx0, gy0, cell, vertices, cum, closed):
    """(s, u) of every point; s = -1 outside reach."""
    n = xyz.shape[0]
    s = np.empty(n, dtype=np.float64)
    u = np.empty(n, dtype=np.float32)
    length = cum[cum.shape[0] - 1]
    inv = 1.0 / cell
    for i in range(n):
        si, ui = _curve_position(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), grid, gx0, gy0,
                                 inv, vertices, cum, closed, length)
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
def _project_chunk(xyz, lo, hi, depth, index, grid, gx0, gy0, inv_cell, vertices, cum, closed,
                   length, spacing, width, ground, j0, start_u, p, radius, arc_rows, top_rows,
                   step, height):
    w2 = 2 * width
    for i in range(lo, hi):
        s, u = _curve_position(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), grid, gx0, gy0,
                               inv_cell, vertices, cum, closed, length)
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


@nb.njit(parallel=True, cache=True)
def project_points(xyz, grid, gx0, gy0, cell, vertices, cum, closed, spacing, width,
                   ground, j0, start_u, p, radius, arc_rows, top_rows, step, height, nchunks):
    """Z-buffer every point into both paths' columns.

    ``ground`` is per base column; ``j0`` and ``start_u`` are per image column (2 * width:
    path a then path b, path b's column c imaging base column width - 1 - c). The points are
    split into ``nchunks`` ranges, each z-buffered into its own buffers in parallel, then
    merged; ties go to the lower point index, so the result does not depend on threading.

    Returns the (height, 2 * width) depth buffer (inf where empty) and the index of the
    point in each pixel (-1 where empty).
    """
    n = xyz.shape[0]
    w2 = 2 * width
    length = cum[cum.shape[0] - 1]
    inv = 1.0 / cell
    depths = np.full((nchunks, height, w2), np.inf, dtype=np.float32)
    indices = np.full((nchunks, height, w2), -1, dtype=np.int64)
    for t in nb.prange(nchunks):
        lo = n * t // nchunks
        hi = n * (t + 1) // nchunks
        _project_chunk(xyz, lo, hi, depths[t], indices[t], grid, gx0, gy0, inv, vertices, cum,
                       closed, length, spacing, width, ground, j0, start_u, p, radius,
                       arc_rows, top_rows, step, height)
    depth = depths[0].copy()
    index = indices[0].copy()
    for t in range(1, nchunks):
        for r in nb.prange(height):
            for c in range(w2):
                d = depths[t, r, c]
                if d < depth[r, c]:  # chunks are in index order: equal depth keeps the first
                    depth[r, c] = d
                    index[r, c] = indices[t, r, c]
    return depth, index


@nb.njit(cache=True)
def fill_holes(depth, index, c0, c1, min_neighbours):
    """Fill empty pixels of columns [c0, c1) that have >= ``min_neighbours`` observed pixels
    among their 8 neighbours (within those columns) with the nearest neighbour's depth and
    point. Decisions use the unfilled image only. Returns the number of pixels filled."""
    h = depth.shape[0]
    todo_r = np.empty(h * (c1 - c0) // 4 + 16, dtype=np.int64)
    todo_c = np.empty_like(todo_r)
    todo_d = np.empty(todo_r.shape[0], dtype=np.float32)
    todo_i = np.empty_like(todo_r)
    n = 0
    for r in range(h):
        for c in range(c0, c1):
            if index[r, c] >= 0:
                continue
            count = 0
            best = np.float32(np.inf)
            pick = -1
            for dr in range(-1, 2):
                rr = r + dr
                if rr < 0 or rr >= h:
                    continue
                for dc in range(-1, 2):
                    cc = c + dc
                    if (dr == 0 and dc == 0) or cc < c0 or cc >= c1:
                        continue
                    if index[rr, cc] >= 0:
                        count += 1
                        if depth[rr, cc] < best:
                            best = depth[rr, cc]
                            pick = index[rr, cc]
            if count >= min_neighbours:
                if n == todo_r.shape[0]:
                    grow = 2 * n
                    todo_r = np.concatenate((todo_r, np.empty(grow - n, np.int64)))
                    todo_c = np.concatenate((todo_c, np.empty(grow - n, np.int64)))
                    todo_d = np.concatenate((todo_d, np.empty(grow - n, np.float32)))
                    todo_i = np.concatenate((todo_i, np.empty(grow - n, np.int64)))
                todo_r[n] = r
                todo_c[n] = c
                todo_d[n] = best
                todo_i[n] = pick
                n += 1
    for k in range(n):
        depth[todo_r[k], todo_c[k]] = todo_d[k]
        index[todo_r[k], todo_c[k]] = todo_i[k]
    return n


@nb.njit(parallel=True, cache=True)
def gather_pixels(index, colors, has_colors, shadow, has_shadow, rgb_out, shadow_out):
    """Colour (and shadow flag) of each pixel's point; grey where the cloud has no colour."""
    h, w = index.shape
    for r in nb.prange(h):
        for c in range(w):
            i = index[r, c]
            if i < 0:
                continue
            for ch in range(3):
                rgb_out[ch, r, c] = colors[i, ch] if has_colors else np.float32(0.5)
            if has_shadow:
                shadow_out[r, c] = shadow[i]
