"""Course quilting: an exemplar colour fill that keeps each restored pixel at its own height.

In an MCOP image a row is a height above the structure's base line and a column a position
along its faces, so the courses of a wall run along the rows: the stones that belonged in an
eroded top are like the stones observed *at the same rows* where the wall still stands.
PatchMatch searches the whole image and may copy a foundation stone into a wall top, and its
patch voting averages overlapping copies (softer texture than the site's). Course quilting
is image quilting (Efros & Freeman, SIGGRAPH 2001) restricted to horizontal offsets:

1. The image is cut into full-height column blocks of ``block`` pixels overlapping by
   ``overlap``, processed left to right.
2. For a block with unobserved pixels, candidate sources are blocks at the same rows
   elsewhere in the image (``candidates`` random starts, seeded, plus the block that
   continues the previous block's source). Each is scored by the colour difference on a
   random sample of the pixels the block already holds (observed pixels within ``context``
   pixels of the holes, and the overlap the previous block filled) plus a penalty for the
   holes it cannot cover (its own pixels there unobserved). The continuation gets a bonus:
   long contiguous copies have no seams.
3. The best source's observed pixels fill the block's holes; where the source changed, the
   overlap is split along the minimum-error vertical cut (dynamic programming), so a seam
   follows the joints between stones where it can.

Unobserved pixels the observed ones close over (a scan's sampling gaps, ``gap``) are not
holes: OpenCV Telea fills them first from the pixels around them, and a copied block takes
its source's gaps so filled with it (so it has no speckle of its own). Up to ``passes``
passes quilt what the previous passes' sources could not cover; what is left (rows observed
nowhere, for example: a few per cent of a wall's holes) is filled by OpenCV Telea from
everything filled so far.

Every quilted pixel is a pixel of the same structure at the same row (observed, or a sampling
gap among observed ones), copied, not blended: the site's own colours (no pull towards a
mean) and its own local contrast.
Deterministic for a given ``seed``.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import binary_closing, distance_transform_edt

BLOCK = 32
OVERLAP = 8
CONTEXT = 12
CANDIDATES = 400
SAMPLES = 256  # context and hole pixels a candidate is scored on
PASSES = 3  # later passes quilt what the first one's sources could not cover
GAP = 1  # unobserved pixels the observed ones close over (a 3 x 3 closing) are sampling gaps
CONTINUE_BONUS = 0.85  # the continuation's score is multiplied by this
COVER_WEIGHT = 1.0  # penalty per unit of uncovered hole fraction (colour error is 0..3)


def _min_cut(err: np.ndarray) -> np.ndarray:
    """Column index, per row, of the minimum-cost top-to-bottom path through ``err`` (h, w)
    moving at most one column per row (pixels left of it keep the old fill)."""
    cost = err.astype(np.float64)
    h, w = cost.shape
    for r in range(1, h):
        p = cost[r - 1]
        left = np.concatenate([[np.inf], p[:-1]])
        right = np.concatenate([p[1:], [np.inf]])
        cost[r] += np.minimum(p, np.minimum(left, right))
    cut = np.empty(h, dtype=np.int64)
    cut[-1] = int(np.argmin(cost[-1]))
    for r in range(h - 2, -1, -1):
        j = cut[r + 1]
        lo, hi = max(j - 1, 0), min(j + 2, w)
        cut[r] = lo + int(np.argmin(cost[r, lo:hi]))
    return cut


def _telea(rgb: np.ndarray, known: np.ndarray) -> np.ndarray:
    """OpenCV Telea (radius 2) of 8-bit colour from the ``known`` pixels: (3, H, W) float32."""
    import cv2

    src = np.rint(np.clip(np.where(known[None], rgb, 0.0), 0, 1) * 255).astype(np.uint8)
    near = cv2.inpaint(np.ascontiguousarray(src.transpose(1, 2, 0)),
                       (~known).astype(np.uint8), 2, cv2.INPAINT_TELEA)
    return near.transpose(2, 0, 1).astype(np.float32) / 255.0


def _sample(mask: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of up to SAMPLES of ``mask``'s True pixels (all if fewer)."""
    r, c = np.nonzero(mask)
    if r.size > SAMPLES:
        keep = rng.choice(r.size, SAMPLES, replace=False)
        r, c = r[keep], c[keep]
    return r, c


def course_quilt(rgb: np.ndarray, known: np.ndarray, *, block: int = BLOCK,
                 overlap: int = OVERLAP, context: int = CONTEXT,
                 candidates: int = CANDIDATES, gap: int = GAP, passes: int = PASSES,
                 seed: int = 0, fallback: bool = True) -> np.ndarray:
    """Fill the pixels where ``known`` is False with observed pixels of the same rows.

    rgb : (3, H, W) float colour in 0..1 (anything where not known); known : (H, W) bool.
    ``gap``: unobserved pixels that a closing of the observed ones by a ``2 gap + 1`` square
    covers are gaps in the scan's sampling, not holes: OpenCV Telea fills them from their own
    neighbours, and copies take them with the observed pixels around them (0: quilt them).
    Returns (3, H, W) float32, ``rgb`` bit for bit where known. With ``fallback`` (default)
    every pixel is filled (the leftovers by OpenCV Telea); without it the leftovers are NaN.
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    known = np.asarray(known, dtype=bool)
    if rgb.ndim != 3 or rgb.shape[1:] != known.shape:
        raise ValueError(f"rgb (3, H, W) and known (H, W) must agree, got {rgb.shape} and "
                         f"{known.shape}")
    if not 0 <= overlap < block:
        raise ValueError(f"overlap must be in [0, block), got {overlap} for block {block}")
    out = np.where(known[None], np.nan_to_num(rgb), 0.0).astype(np.float32)
    if known.all() or not known.any():
        return rgb.copy() if known.all() else out
    holes_all = ~known
    if gap:
        holes_all &= ~binary_closing(known, structure=np.ones((2 * gap + 1,) * 2, bool),
                                     border_value=1)
        gaps = ~known & ~holes_all
        if gaps.any():  # Telea from the pixels around them
            out = np.where(gaps[None], _telea(out, known), out)
    source = ~holes_all  # observed pixels and their gaps: what a copy may take
    src_rgb = out.copy()  # sources are never earlier copies
    have = source.copy()  # pixels holding a colour: observed, gap or quilted
    rng = np.random.default_rng(seed)
    for _ in range(passes):  # later passes: the holes the chosen sources could not cover
        remaining = ~have
        if not remaining.any():
            break
        _quilt_pass(out, have, remaining, src_rgb, source, rng, block=block, overlap=overlap,
                    context=context, candidates=candidates)
    done = have
    out = np.where(known[None], rgb, out)
    if done.all():
        return out.astype(np.float32)
    if not fallback:
        return np.where(done[None], out, np.nan).astype(np.float32)
    return np.where(known[None], rgb, _telea(out, done)).astype(np.float32)


def _quilt_pass(out, have, holes_all, src_rgb, source, rng, *, block, overlap, context,
                candidates) -> None:
    """One left-to-right pass over the blocks holding ``holes_all`` pixels (in place)."""
    _, height, width = out.shape
    # pixels near a hole (within ``context``): what a candidate's fit is judged on
    near_hole = distance_transform_edt(~holes_all) <= context
    step = block - overlap
    prev: int | None = None  # the previous block's source start
    for c0 in range(0, max(width - overlap, 1), step):
        c1 = min(c0 + block, width)
        bw = c1 - c0
        holes = holes_all[:, c0:c1]
        if bw >= width or not holes.any():
            prev = None
            continue
        rows = np.flatnonzero(holes.any(axis=1))
        ra, rb = max(int(rows[0]) - context, 0), min(int(rows[-1]) + 1 + context, height)
        holes = holes[ra:rb]
        target = out[:, ra:rb, c0:c1]
        held = have[ra:rb, c0:c1]
        starts = rng.integers(0, width - bw + 1, candidates)
        cont = None if prev is None else prev + step
        if cont is not None and 0 <= cont <= width - bw:
            starts = np.concatenate([[cont], starts])
        else:
            cont = None
        starts = starts[np.abs(starts - c0) >= bw]  # never the block itself
        if starts.size == 0:
            prev = None
            continue
        # candidates are scored on samples: up to SAMPLES context pixels (held, near a hole:
        # observed ones and the overlap the previous block quilted) and SAMPLES hole pixels
        cr, cc = _sample(held & near_hole[ra:rb, c0:c1], rng)
        hr, hc = _sample(holes, rng)
        ctx_src = src_rgb[:, ra + cr[None], starts[:, None] + cc[None]]  # (3, N, K)
        ctx_ok = source[ra + cr[None], starts[:, None] + cc[None]]  # (N, K)
        diff = ((ctx_src - target[:, cr, cc][:, None]) ** 2).sum(axis=0)
        err = (diff * ctx_ok).sum(axis=1) / np.maximum(ctx_ok.sum(axis=1), 1)
        cover = source[ra + hr[None], starts[:, None] + hc[None]].mean(axis=1)
        score = err + COVER_WEIGHT * (1.0 - cover)
        if cont is not None:
            score[0] *= CONTINUE_BONUS
        best = int(np.argmin(score))
        s0 = int(starts[best])
        src = src_rgb[:, ra:rb, s0:s0 + bw]
        src_known = source[ra:rb, s0:s0 + bw]
        paste = holes & src_known
        if prev is not None and s0 != cont and overlap:
            ov = min(overlap, bw)
            old = held[:, :ov] & holes[:, :ov]  # quilted by the previous block
            seam = np.where(old & src_known[:, :ov],
                            ((src[:, :, :ov] - target[:, :, :ov]) ** 2).sum(axis=0), 0.0)
            cut = _min_cut(seam)
            paste[:, :ov] &= ~((np.arange(ov)[None] < cut[:, None]) & old)
        target[:, paste] = src[:, paste]
        have[ra:rb, c0:c1] |= paste
        prev = s0


__all__ = ["course_quilt"]
