"""Numba kernels of the binary readers: one pass for the bounds, one for the conversion.

The columns are strided views straight into the memory-mapped file (a structured record
per point), so nothing is copied before the kernels run; each kernel reads its columns
once, in parallel blocks. The plain functions in :mod:`pirqa.io.ply` validate and call them,
and the tests hold the NumPy reader as the reference.
"""

from __future__ import annotations

import numba as nb
import numpy as np

BLOCK = 1 << 16  # points per parallel block


@nb.njit(parallel=True, cache=True)
def xyz_bounds(x, y, z):
    """Per-axis min and max of the finite points and the number of non-finite ones.

    ``x``, ``y``, ``z``: (N,) numeric arrays of any layout. Returns ``lo`` (3,), ``hi`` (3,)
    float64 and the count of points with a NaN or infinite coordinate.
    """
    n = x.shape[0]
    blocks = (n + BLOCK - 1) // BLOCK
    lo = np.full((blocks, 3), np.inf)
    hi = np.full((blocks, 3), -np.inf)
    bad = np.zeros(blocks, dtype=np.int64)
    for b in nb.prange(blocks):
        l0 = l1 = l2 = np.inf
        h0 = h1 = h2 = -np.inf
        count = 0
        for i in range(b * BLOCK, min((b + 1) * BLOCK, n)):
            xi = np.float64(x[i])
            yi = np.float64(y[i])
            zi = np.float64(z[i])
            if np.isfinite(xi) and np.isfinite(yi) and np.isfinite(zi):
                l0 = min(l0, xi)
                l1 = min(l1, yi)
                l2 = min(l2, zi)
                h0 = max(h0, xi)
                h1 = max(h1, yi)
                h2 = max(h2, zi)
            else:
                count += 1
        lo[b, 0], lo[b, 1], lo[b, 2] = l0, l1, l2
        hi[b, 0], hi[b, 1], hi[b, 2] = h0, h1, h2
        bad[b] = count
    out_lo = np.full(3, np.inf)
    out_hi = np.full(3, -np.inf)
    for b in range(blocks):
        for k in range(3):
            out_lo[k] = min(out_lo[k], lo[b, k])
            out_hi[k] = max(out_hi[k], hi[b, k])
    return out_lo, out_hi, bad.sum()


@nb.njit(parallel=True, cache=True)
def local_xyz(x, y, z, origin, out):
    """``out[i] = float32((x, y, z)[i] - origin)``, the subtraction in float64.

    ``origin``: (3,) float64; ``out``: (N, 3) float32, written in place.
    """
    n = x.shape[0]
    o0, o1, o2 = origin[0], origin[1], origin[2]
    for i in nb.prange(n):
        out[i, 0] = np.float32(np.float64(x[i]) - o0)
        out[i, 1] = np.float32(np.float64(y[i]) - o1)
        out[i, 2] = np.float32(np.float64(z[i]) - o2)


@nb.njit(parallel=True, cache=True)
def unit_colors(r, g, b, full_scale, out):
    """Integer colours -> float32 in [0, 1]: ``clip(float32(v) / full_scale, 0, 1)``.

    The division is made in float32, as the reference reader makes it.
    ``full_scale``: float32; ``out``: (N, 3) float32, written in place.
    """
    n = r.shape[0]
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for i in nb.prange(n):
        out[i, 0] = min(max(np.float32(r[i]) / full_scale, zero), one)
        out[i, 1] = min(max(np.float32(g[i]) / full_scale, zero), one)
        out[i, 2] = min(max(np.float32(b[i]) / full_scale, zero), one)
