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
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic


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


# columns of the segment table that build_lookup makes (one row per curve segment)
SEG_AX, SEG_AY, SEG_DX, SEG_DY, SEG_INV_L2, SEG_INV_LEN, SEG_STRAIGHT, SEG_RUN_LO, \
    SEG_RUN_HI = range(9)
SEG_COLUMNS = 9


def segment_table(vertices: np.ndarray, closed: bool, tolerance: float = 1e-9) -> np.ndarray:
    """Per segment: start, direction, 1/length², 1/length, whether both neighbours are
    collinear with it (then a point whose foot falls inside it is nearest to it), and the
    first and last segment of the run of such segments it belongs to (all on one line)."""
    a = vertices[:-1]
    d = vertices[1:] - a
    l2 = np.maximum((d ** 2).sum(axis=1), 1e-300)
    table = np.zeros((len(d), SEG_COLUMNS), dtype=np.float64)
    table[:, SEG_AX], table[:, SEG_AY] = a[:, 0], a[:, 1]
    table[:, SEG_DX], table[:, SEG_DY] = d[:, 0], d[:, 1]
    table[:, SEG_INV_L2] = 1.0 / l2
    table[:, SEG_INV_LEN] = 1.0 / np.sqrt(l2)
    unit = d * table[:, SEG_INV_LEN, None]
    cross_next = np.abs(unit[:-1, 0] * unit[1:, 1] - unit[:-1, 1] * unit[1:, 0])
    dot_next = (unit[:-1] * unit[1:]).sum(axis=1)
    joint = (cross_next < tolerance) & (dot_next > 0)  # segment k and k + 1 are collinear
    if closed:  # a ring's last segment joins its first
        wrap = np.abs(unit[-1, 0] * unit[0, 1] - unit[-1, 1] * unit[0, 0]) < tolerance \
            and (unit[-1] * unit[0]).sum() > 0
        joint = np.append(joint, wrap)
        before, after = np.roll(joint, 1), joint
    else:
        before = np.concatenate([[False], joint])
        after = np.concatenate([joint, [False]])
    straight = before & after
    table[:, SEG_STRAIGHT] = straight
    begins = np.concatenate([[True], straight[1:] != straight[:-1]])
    run = np.cumsum(begins) - 1
    starts = np.flatnonzero(begins)
    ends = np.append(starts[1:], len(d)) - 1
    table[:, SEG_RUN_LO] = starts[run]
    table[:, SEG_RUN_HI] = ends[run]
    return table


@nb.njit(inline="always", cache=True)
def _curve_position(x, y, grid, gx0, gy0, inv_cell, vertices, cum, closed, length, table):
    """Arc length s (-1 outside the lookup's reach) and signed offset u (left positive).

    Fast path: the lookup cell's segment lies on a straight run and the point's foot falls
    inside it or a straight neighbour, which is then the nearest (one dot and one cross
    product; the lookup cell's segment is often one off, a cell being a segment wide).
    Otherwise walk along
    the curve from that segment while the distance drops (a few steps at most, more only
    deep inside a corner's fan).
    """
    ny, nx = grid.shape
    fx = (x - gx0) * inv_cell
    fy = (y - gy0) * inv_cell
    if not (fx >= 0.0 and fy >= 0.0 and fx < nx and fy < ny):  # NaN fails too
        return -1.0, 0.0
    k = grid[int(fy), int(fx)]
    if k < 0:
        return -1.0, 0.0
    qx = x - table[k, SEG_AX]
    qy = y - table[k, SEG_AY]
    dx = table[k, SEG_DX]
    dy = table[k, SEG_DY]
    t = (qx * dx + qy * dy) * table[k, SEG_INV_L2]
    nseg = vertices.shape[0] - 1
    if table[k, SEG_STRAIGHT] != 0.0:
        # k lies on a straight run whose every segment has collinear neighbours: a foot
        # falling in the run falls in its nearest segment (the lookup cell's segment may be
        # a few off: cells are a segment wide and the raster is not aligned with the run)
        j = math.floor(t)
        k2 = k + j
        if table[k, SEG_RUN_LO] <= k2 <= table[k, SEG_RUN_HI]:
            kk = int(k2)
            return cum[kk] + (t - j) * (cum[kk + 1] - cum[kk]), \
                (dx * qy - dy * qx) * table[k, SEG_INV_LEN]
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


@nb.njit(parallel=True, cache=True)
def curve_coords(xyz, grid, gx0, gy0, cell, vertices, cum, closed, table):
    """(s, u) of every point; s = -1 outside reach."""
    n = xyz.shape[0]
    s = np.empty(n, dtype=np.float64)
    u = np.empty(n, dtype=np.float32)
    length = cum[cum.shape[0] - 1]
    inv = 1.0 / cell
    for i in nb.prange(n):
        si, ui = _curve_position(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), grid, gx0, gy0,
                                 inv, vertices, cum, closed, length, table)
        s[i] = si
        u[i] = ui
    return s, u


# columns of the per-image-column table that project_points makes from j0 and start_u
COL_VC, COL_C1, COL_C2, COL_MID, COL_START_U, COL_J0 = range(6)


@nb.njit(inline="always", cache=True)
def _row_depth(u, v, cols, col, p, radius, band, arc_rows, top_rows, step):
    """Row and depth of the in-plane point (u, v) in image column ``col`` (its turtle's
    turn row, arc centres and start in ``cols``); row -1 where the column does not see it.
    """
    vc = cols[col, COL_VC]
    c1 = cols[col, COL_C1]
    c2 = cols[col, COL_C2]
    j0 = int(cols[col, COL_J0])
    if v < vc:
        if c2 + 2 * p < u < c1 - 2 * p and v >= vc - band:
            # a top surface just below the guide: seen from above, not edge-on from the side
            t = int(math.floor((c1 - u) / p + 0.5))
            return j0 + arc_rows + t, vc + radius - v
        if u >= cols[col, COL_MID]:
            if v < 0.0:
                return -1, 0.0
            return int(v / p), cols[col, COL_START_U] - u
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


def column_table(j0: np.ndarray, start_u: np.ndarray, p: float, radius: float,
                 top_rows: int) -> np.ndarray:
    """Per image column: the guide row's centre height, both arc centres' offsets, their
    midpoint, the camera's start offset and the turn row, as ``_row_depth`` reads them."""
    cols = np.empty((len(j0), 6), dtype=np.float64)
    cols[:, COL_VC] = p * (np.asarray(j0, dtype=np.float64) + 0.5)
    cols[:, COL_C1] = np.asarray(start_u, dtype=np.float64) - radius
    cols[:, COL_C2] = cols[:, COL_C1] - top_rows * p
    cols[:, COL_MID] = 0.5 * (cols[:, COL_C1] + cols[:, COL_C2])
    cols[:, COL_START_U] = start_u
    cols[:, COL_J0] = j0
    return cols


@intrinsic
def _f32_bits(typingctx, x):
    """The bit pattern of a float32 as a uint32 (ordered like the value for x >= 0)."""
    if not (isinstance(x, types.Float) and x.bitwidth == 32):
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.uint32(x), codegen


@intrinsic
def _bits_f32(typingctx, x):
    """The float32 whose bit pattern is the uint32 x."""
    if not (isinstance(x, types.Integer) and x.bitwidth == 32):
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(x), codegen


EMPTY = np.uint64(0xFFFF_FFFF_FFFF_FFFF)
MAX_POINTS = 2 ** 31 - 1  # a point index must fit the int32 index buffer (and the key)


@nb.njit(parallel=True, cache=True)
def count_nonfinite(xyz):
    """Number of rows of ``xyz`` with a NaN or infinite coordinate."""
    n = 0
    for i in nb.prange(xyz.shape[0]):
        if not (np.isfinite(xyz[i, 0]) and np.isfinite(xyz[i, 1]) and np.isfinite(xyz[i, 2])):
            n += 1
    return n


@nb.njit(inline="always", cache=True)
def _project_chunk(xyz, lo, hi, keys, grid, gx0, gy0, inv_cell, vertices, cum, closed,
                   length, table, spacing, width, ground, cols, p, radius, arc_rows,
                   top_rows, step, height):
    """Z-buffer points [lo, hi) into ``keys`` (column-major: a column's rows are adjacent in
    memory, as a scan's neighbouring points mostly fall in one column): depth bits in the
    high word, point index in the low word, so one unsigned minimum keeps the nearest point
    (the lower index on a tie)."""
    w2 = 2 * width
    band = min(radius, 0.1)
    for i in range(lo, hi):
        s, u = _curve_position(np.float64(xyz[i, 0]), np.float64(xyz[i, 1]), grid, gx0, gy0,
                               inv_cell, vertices, cum, closed, length, table)
        if s < 0.0:
            continue
        c = int(s / spacing)
        if c >= width:
            c = width - 1
        v = np.float64(xyz[i, 2]) - ground[c]
        # path a sees the point at +u in column c, path b at -u in its mirrored column
        row, d = _row_depth(u, v, cols, c, p, radius, band, arc_rows, top_rows, step)
        _zbuffer(keys, c, row, d, i, height)
        col = w2 - 1 - c
        row, d = _row_depth(-u, v, cols, col, p, radius, band, arc_rows, top_rows, step)
        _zbuffer(keys, col, row, d, i, height)


@nb.njit(inline="always", cache=True)
def _zbuffer(keys, col, row, d, i, height):
    """Keep point i at (row, col) if it is nearer than what is there (or ties, lower)."""
    if row < 0 or row >= height or d <= 0.0:
        return
    key = (np.uint64(_f32_bits(np.float32(d))) << np.uint64(32)) | np.uint64(i)
    if key < keys[col, row]:
        keys[col, row] = key


@nb.njit(parallel=True, cache=True)
def project_points(xyz, grid, gx0, gy0, cell, vertices, cum, closed, table, spacing, width,
                   ground, cols, p, radius, arc_rows, top_rows, step, height, nchunks):
    """Z-buffer every point into both paths' columns.

    ``ground`` is per base column; ``cols`` (``column_table``) per image column (2 * width:
    path a then path b, path b's column c imaging base column width - 1 - c). The points are
    split into ``nchunks`` ranges, each z-buffered into its own buffer in parallel, then
    merged; ties go to the lower point index, so the result does not depend on threading.

    Returns the (height, 2 * width) depth buffer (inf where empty) and the index of the
    point in each pixel (-1 where empty).
    """
    n = xyz.shape[0]
    w2 = 2 * width
    length = cum[cum.shape[0] - 1]
    inv = 1.0 / cell
    keys = np.empty((nchunks, w2, height), dtype=np.uint64)
    for t in nb.prange(nchunks):
        keys[t] = EMPTY
        lo = n * t // nchunks
        hi = n * (t + 1) // nchunks
        _project_chunk(xyz, lo, hi, keys[t], grid, gx0, gy0, inv, vertices, cum, closed,
                       length, table, spacing, width, ground, cols, p, radius, arc_rows,
                       top_rows, step, height)
    depth = np.empty((height, w2), dtype=np.float32)
    index = np.empty((height, w2), dtype=np.int32)
    block = 64  # merge and transpose in square blocks
    nbc = (w2 + block - 1) // block
    for b in nb.prange(nbc):
        for r0 in range(0, height, block):
            for c in range(b * block, min(w2, (b + 1) * block)):
                for r in range(r0, min(height, r0 + block)):
                    key = keys[0, c, r]
                    for t in range(1, nchunks):
                        if keys[t, c, r] < key:
                            key = keys[t, c, r]
                    if key == EMPTY:
                        depth[r, c] = np.inf
                        index[r, c] = -1
                    else:
                        depth[r, c] = _bits_f32(np.uint32(key >> np.uint64(32)))
                        index[r, c] = np.int32(key & np.uint64(0x7FFF_FFFF))
    return depth, index


@nb.njit(inline="always", cache=True)
def _fill_row(depth, index, observed, filled, r, c0, c1, min_neighbours):
    """Row r of fill_holes, columns [c0, c1) (one path)."""
    h = depth.shape[0]
    for c in range(c0, c1):
        if observed[r, c]:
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
                if observed[rr, cc]:
                    count += 1
                    if depth[rr, cc] < best:
                        best = depth[rr, cc]
                        pick = index[rr, cc]
        if count >= min_neighbours:
            depth[r, c] = best
            index[r, c] = pick
            filled[r] += 1


@nb.njit(parallel=True, cache=True)
def fill_holes(depth, index, bounds, min_neighbours):
    """Fill, in place, empty pixels that have >= ``min_neighbours`` observed pixels among
    their 8 neighbours with the nearest neighbour's depth and point. ``bounds`` splits the
    columns into paths ([bounds[k], bounds[k + 1]) each); neighbours are looked for within a
    path. Decisions use the unfilled image only: a pixel reads only neighbours observed
    before filling, which filling never changes, so rows run in parallel without copies.
    Returns the number of pixels filled."""
    h, w = depth.shape
    observed = np.empty((h, w), dtype=np.bool_)
    for r in nb.prange(h):
        for c in range(w):
            observed[r, c] = index[r, c] >= 0
    filled = np.zeros(h, dtype=np.int64)
    for r in nb.prange(h):
        for path in range(bounds.shape[0] - 1):
            _fill_row(depth, index, observed, filled, r, bounds[path], bounds[path + 1],
                      min_neighbours)
    return filled.sum()


@nb.njit(parallel=True, cache=True)
def gather_pixels(index, colors, has_colors, shadow, has_shadow, rgb_out, shadow_out):
    """Colour (and shadow flag) of each pixel's point; grey where the cloud has no colour.

    Column by column: a column's points lie close together in a scan's order, so the
    colour reads stay in cache.
    """
    h, w = index.shape
    for c in nb.prange(w):
        for r in range(h):
            i = index[r, c]
            if i < 0:
                continue
            for ch in range(3):
                rgb_out[ch, r, c] = colors[i, ch] if has_colors else np.float32(0.5)
            if has_shadow:
                shadow_out[r, c] = shadow[i]
