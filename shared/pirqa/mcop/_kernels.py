"""Numba kernels of the MCOP projection. Private: call them through pirqa.mcop.project.

The ground-plane lookup stores, for each raster cell near the base curve, the index of the
curve segment nearest to it. A point on a straight run finds its own segment from that one
with a dot product; elsewhere it walks along the curve from it while the distance drops,
which is exact except where the distance has a second minimum further along (deep inside a
corner's fan). The projection then z-buffers each point into both camera paths in one pass
(``project_points``), and ``compose_pixels`` turns the z-buffer into the image's channels.
"""

from __future__ import annotations

import itertools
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
def _cell_segment(x, y, grid, gx0, gy0, inv_cell):
    """The lookup cell's segment under (x, y); -1 outside the lookup's reach."""
    ny, nx = grid.shape
    fx = (x - gx0) * inv_cell
    fy = (y - gy0) * inv_cell
    if not (fx >= 0.0 and fy >= 0.0 and fx < nx and fy < ny):  # NaN fails too
        return -1
    return grid[int(fy), int(fx)]


@nb.njit(inline="always", cache=True)
def _straight_foot(x, y, k, table):
    """Fast path from the cell's segment k: where k lies on a straight run (every segment of
    it has collinear neighbours) and the foot of (x, y) falls in the run, the segment the
    foot falls in is the nearest one. Returns that segment (-1 where the fast path does not
    apply), the foot's fraction along it and the signed offset u. The cell's segment may be
    a few off (cells are several segments wide and not aligned with the run): one dot and
    one cross product still find the right one."""
    if table[k, SEG_STRAIGHT] == 0.0:
        return -1, 0.0, 0.0
    qx = x - table[k, SEG_AX]
    qy = y - table[k, SEG_AY]
    dx = table[k, SEG_DX]
    dy = table[k, SEG_DY]
    t = (qx * dx + qy * dy) * table[k, SEG_INV_L2]
    j = math.floor(t)
    k2 = k + j
    if not (table[k, SEG_RUN_LO] <= k2 <= table[k, SEG_RUN_HI]):
        return -1, 0.0, 0.0
    return int(k2), t - j, (dx * qy - dy * qx) * table[k, SEG_INV_LEN]


@nb.njit(inline="always", cache=True)
def _walk_position(x, y, k, vertices, cum, closed, length):
    """Arc length s and signed offset u of (x, y), walking along the curve from segment k
    while the distance drops (a few steps at most, more only deep inside a corner's fan)."""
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


@nb.njit(inline="always", cache=True)
def _curve_position(x, y, grid, gx0, gy0, inv_cell, vertices, cum, closed, length, table):
    """Arc length s (-1 outside the lookup's reach) and signed offset u (left positive)."""
    k = _cell_segment(x, y, grid, gx0, gy0, inv_cell)
    if k < 0:
        return -1.0, 0.0
    kk, frac, u = _straight_foot(x, y, k, table)
    if kk >= 0:
        return cum[kk] + frac * (cum[kk + 1] - cum[kk]), u
    return _walk_position(x, y, k, vertices, cum, closed, length)


@nb.njit(inline="always", cache=True)
def _curve_column(x, y, grid, gx0, gy0, inv_cell, vertices, cum, closed, length, table,
                  spacing, width):
    """Base column (-1 outside the lookup's reach) and signed offset u of (x, y): what
    ``_curve_position`` gives, with the column ``int(s / spacing)`` taken straight from the
    segment on the fast path (the segments are one column spacing long)."""
    k = _cell_segment(x, y, grid, gx0, gy0, inv_cell)
    if k < 0:
        return -1, 0.0
    kk, _, u = _straight_foot(x, y, k, table)
    if kk >= 0:
        return kk, u
    s, u = _walk_position(x, y, k, vertices, cum, closed, length)
    c = int(s / spacing)
    if c >= width:
        c = width - 1
    return c, u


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


@nb.njit(parallel=True, cache=True)
def sample_columns(xyz, stride, grid, gx0, gy0, cell, vertices, cum, closed, table, spacing,
                   width):
    """Base column (-1 out of reach), offset u (rounded to float32, as ``curve_coords``
    gives it) and height z of every ``stride``-th point, and how many of those have a NaN or
    infinite coordinate (their column is -1)."""
    m = (xyz.shape[0] + stride - 1) // stride
    col = np.empty(m, dtype=np.int64)
    u = np.empty(m, dtype=np.float64)
    z = np.empty(m, dtype=np.float64)
    bad = np.zeros(m, dtype=np.int8)
    length = cum[cum.shape[0] - 1]
    inv = 1.0 / cell
    for j in nb.prange(m):
        i = j * stride
        x = np.float64(xyz[i, 0])
        y = np.float64(xyz[i, 1])
        zz = np.float64(xyz[i, 2])
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(zz)):
            bad[j] = 1
            col[j] = -1
            continue
        c, uu = _curve_column(x, y, grid, gx0, gy0, inv, vertices, cum, closed, length,
                              table, spacing, width)
        col[j] = c
        u[j] = np.float32(uu)
        z[j] = zz
    return col, u, z, bad.sum()


@nb.njit(cache=True)
def column_extreme(col, values, keep, width, highest):
    """Per column (0 .. width - 1): the lowest (or, with ``highest``, the highest) of the
    kept values that fall in it; +inf (-inf) where none does."""
    out = np.full(width, -np.inf if highest else np.inf)
    for i in range(col.shape[0]):
        if keep[i]:
            c = col[i]
            if (values[i] > out[c]) if highest else (values[i] < out[c]):
                out[c] = values[i]
    return out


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
BLOCK = 256  # points per block of _project_chunk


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
    (the lower index on a tie). Returns the number of points with a NaN or infinite
    coordinate (skipped: the caller refuses the cloud).

    Block by block: first every point's base column, offset and height (into buffers that
    stay in L1), then both paths' rows, depths and z-buffer updates. Two simpler loops keep
    more in registers than one: about a fifth faster than one pass, same results.
    """
    w2 = 2 * width
    band = min(radius, 0.1)
    bad = 0
    cb = np.empty(BLOCK, dtype=np.int64)
    ub = np.empty(BLOCK, dtype=np.float64)
    vb = np.empty(BLOCK, dtype=np.float64)
    for start in range(lo, hi, BLOCK):
        m = min(BLOCK, hi - start)
        for j in range(m):
            i = start + j
            x = np.float64(xyz[i, 0])
            y = np.float64(xyz[i, 1])
            z = np.float64(xyz[i, 2])
            c, u = _curve_column(x, y, grid, gx0, gy0, inv_cell, vertices, cum, closed,
                                 length, table, spacing, width)
            if c < 0:  # out of reach; a NaN or infinite x or y lands here too
                if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                    bad += 1
            elif not np.isfinite(z):
                bad += 1
                c = -1
            cb[j] = c
            ub[j] = u
            vb[j] = z - ground[max(c, 0)]
        for j in range(m):
            c = cb[j]
            if c < 0:
                continue
            # path a sees the point at +u in column c, path b at -u in its mirrored column
            row, d = _row_depth(ub[j], vb[j], cols, c, p, radius, band, arc_rows, top_rows,
                                step)
            _zbuffer(keys, c, row, d, start + j, height)
            col = w2 - 1 - c
            row, d = _row_depth(-ub[j], vb[j], cols, col, p, radius, band, arc_rows,
                                top_rows, step)
            _zbuffer(keys, col, row, d, start + j, height)
    return bad


@nb.njit(inline="always", cache=True)
def _zbuffer(keys, col, row, d, i, height):
    """Keep point i at (row, col) if it is nearer than what is there (or ties, lower)."""
    if row < 0 or row >= height or d <= 0.0:
        return
    key = (np.uint64(_f32_bits(np.float32(d))) << np.uint64(32)) | np.uint64(i)
    # always store, without a branch on the comparison: which point is nearer is as good
    # as random, and a mispredicted branch costs more than the store
    keys[col, row] = min(key, keys[col, row])


@nb.njit(parallel=True, cache=True)
def project_points(xyz, grid, gx0, gy0, cell, vertices, cum, closed, table, spacing, width,
                   ground, cols, p, radius, arc_rows, top_rows, step, height, nchunks):
    """Z-buffer every point into both paths' columns.

    ``ground`` is per base column; ``cols`` (``column_table``) per image column (2 * width:
    path a then path b, path b's column c imaging base column width - 1 - c). The points are
    split into ``nchunks`` ranges, each z-buffered into its own buffer in parallel, then
    merged; ties go to the lower point index, so the result does not depend on threading.

    Returns the (height, 2 * width) depth buffer (inf where empty), the index of the
    point in each pixel (-1 where empty), and the number of points with a NaN or infinite
    coordinate (left out; checking here spares the caller a pass over the points).
    """
    n = xyz.shape[0]
    w2 = 2 * width
    length = cum[cum.shape[0] - 1]
    inv = 1.0 / cell
    keys = np.empty((nchunks, w2, height), dtype=np.uint64)
    bad = np.zeros(nchunks, dtype=np.int64)
    for t in nb.prange(nchunks):
        keys[t] = EMPTY
        lo = n * t // nchunks
        hi = n * (t + 1) // nchunks
        bad[t] = _project_chunk(xyz, lo, hi, keys[t], grid, gx0, gy0, inv, vertices, cum,
                                closed, length, table, spacing, width, ground, cols, p, radius,
                                arc_rows, top_rows, step, height)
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
    return depth, index, bad.sum()


@nb.njit(inline="always", cache=True)
def _nearest_neighbour(depth, index, r, c, c0, c1, min_neighbours):
    """The nearest of the observed 8-neighbours of (r, c) within columns [c0, c1), as
    (point, depth), if there are at least ``min_neighbours`` of them; else (-1, inf)."""
    h = depth.shape[0]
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
    if count < min_neighbours:
        return -1, np.float32(np.inf)
    return pick, best


TILE = 64  # columns per tile of compose_pixels


def compose_tiles(bounds: np.ndarray) -> np.ndarray:
    """Tiles of at most TILE columns that do not cross a path's bounds: rows of (first
    column, end column, path's first column, path's end column)."""
    tiles = [(a, min(a + TILE, hi), lo, hi)
             for lo, hi in itertools.pairwise(bounds) for a in range(lo, hi, TILE)]
    return np.asarray(tiles, dtype=np.int64).reshape(-1, 4)


@nb.njit(parallel=True, cache=True)
def compose_pixels(depth, index, tiles, fill, min_neighbours, colors, has_colors, shadow,
                   has_shadow, channels, mask, shadow_out):
    """Write the image's colour and depth channels, its mask and shadow flags from the
    z-buffer's ``depth`` and ``index`` (read only), filling sampling gaps on the way.

    With ``fill``, an empty pixel with >= ``min_neighbours`` observed pixels among its 8
    neighbours within its path takes the nearest of them (its depth and its point); the
    decision reads only the z-buffer, so tiles run in parallel. Every pixel of
    ``channels[0:4]``, ``mask`` and (with ``has_shadow``) ``shadow_out`` is written: empty
    pixels get colour 0 and depth inf. Tile by tile (``compose_tiles``), row by row within
    one: the writes run along rows and a tile's points, neighbours in a scan's order, stay
    in cache. Returns the number of pixels filled.
    """
    h = depth.shape[0]
    filled = np.zeros(tiles.shape[0], dtype=np.int64)
    grey = np.float32(0.5)
    for t in nb.prange(tiles.shape[0]):
        a, b, lo, hi = tiles[t, 0], tiles[t, 1], tiles[t, 2], tiles[t, 3]
        n = 0
        for r in range(h):
            for c in range(a, b):
                i = index[r, c]
                d = depth[r, c]
                if i < 0 and fill:
                    i, d = _nearest_neighbour(depth, index, r, c, lo, hi, min_neighbours)
                    if i >= 0:
                        n += 1
                if i < 0:
                    mask[r, c] = False
                    for ch in range(3):
                        channels[ch, r, c] = 0.0
                    channels[3, r, c] = np.inf
                    if has_shadow:
                        shadow_out[r, c] = False
                    continue
                mask[r, c] = True
                for ch in range(3):
                    channels[ch, r, c] = colors[i, ch] if has_colors else grey
                channels[3, r, c] = d
                if has_shadow:
                    shadow_out[r, c] = shadow[i]
        filled[t] = n
    return filled.sum()


@nb.njit(parallel=True, cache=True)
def xy_bounds(xyz):
    """(2,) float64 min and max of the first two columns of ``xyz`` (N, 2 or 3), NaN-blind."""
    n = xyz.shape[0]
    block = 1 << 16
    blocks = (n + block - 1) // block
    lo = np.full((blocks, 2), np.inf)
    hi = np.full((blocks, 2), -np.inf)
    for b in nb.prange(blocks):
        l0 = l1 = np.inf
        h0 = h1 = -np.inf
        for i in range(b * block, min((b + 1) * block, n)):
            x = np.float64(xyz[i, 0])
            y = np.float64(xyz[i, 1])
            l0 = min(l0, x)
            l1 = min(l1, y)
            h0 = max(h0, x)
            h1 = max(h1, y)
        lo[b, 0], lo[b, 1], hi[b, 0], hi[b, 1] = l0, l1, h0, h1
    out_lo = np.full(2, np.inf)
    out_hi = np.full(2, -np.inf)
    for b in range(blocks):
        for k in range(2):
            out_lo[k] = min(out_lo[k], lo[b, k])
            out_hi[k] = max(out_hi[k], hi[b, k])
    return out_lo, out_hi


@nb.njit(parallel=True, cache=True)
def raster_lookup(xyz, grid, x0, y0, cell, out):
    """``out[i]``: whether point ``i`` falls in a true cell of ``grid`` (ny, nx) whose
    corner is ``(x0, y0)``; points off the raster (or NaN) are out. Written in place."""
    n = xyz.shape[0]
    ny, nx = grid.shape
    for i in nb.prange(n):
        fx = np.floor((np.float64(xyz[i, 0]) - x0) / cell)
        fy = np.floor((np.float64(xyz[i, 1]) - y0) / cell)
        if fx >= 0 and fx < nx and fy >= 0 and fy < ny:
            out[i] = grid[np.int64(fy), np.int64(fx)]
        else:
            out[i] = False
