"""Synthetic eroded structures of Andean fieldstone masonry: Pirqa's own test and training data.

The paper's survey data is not public, so Pirqa makes its own: free-standing walls,
rectangular buildings (gable end walls, trapezoidal doorways through the walls, trapezoidal
niches in the inner faces) and round towers, 1.5-6 m tall and 0.4-1.0 m thick. Every
surface of the complete structure (both faces, the top, the wall ends, the doorway and
niche reveals) is sampled at about one point per 2 cm x 2 cm (stratified jitter) and
textured as coursed fieldstone: irregular rounded stones in earth colours, darker recessed
mortar joints, stones protruding or recessed by a few centimetres along the surface normal.

The *truth* is that complete structure. The *input* is its eroded subset, vertically
unbalanced like the paper's Fig. 2b / 6: along the wall, the remaining height follows a
smoothed random profile with collapsed stretches and a few intact ones; whole stones above
the ragged remaining top are gone, the top surface survives only on the intact stretches,
and scattered holes grow more frequent with height. ``shadows=True`` darkens patches of the
input and flags them (``extra["shadow"]``; the truth keeps the true colours).

Everything is vectorised NumPy and seeded: the same arguments give the same sample.

Frames: the structure is built in a local frame (centre line in x, y; z up from the
ground), rotated by a random angle and placed at UTM-like coordinates (EPSG:32718, x near
700 000 m, y near 8 500 000 m, ground at an Andean elevation), so the pipeline meets real
georeferenced magnitudes. The footprint is the wall's centre line in the same CRS.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from pirqa.cloud import PointCloud
from pirqa.errors import PirqaInputError

KINDS = ("wall", "building", "tower")
SPACING = 0.02  # metres between samples at the natural size: one point per 2 cm x 2 cm
CRS = "EPSG:32718"  # WGS 84 / UTM zone 18S (central Peru)

# surface codes, kept per point in extra["surface"]
OUTER, INNER, TOP, END, REVEAL, NICHE = range(6)
SURFACE_NAMES = {OUTER: "outer face", INNER: "inner face", TOP: "top", END: "wall end",
                 REVEAL: "doorway reveal", NICHE: "niche"}

_CHUNK = 1_000_000  # samples shaded at a time: bounds the temporaries for 15 M points
_SIZE_RANGE = (0.5, 3.0)  # n_points first rescales the plan by this much, then the density
_HEIGHT_LIMITS = (1.0, 8.0)
_THICKNESS_LIMITS = (0.2, 1.5)
_MAX_HEIGHT = 6.0  # gable peaks stay below this

# earth colours of Andean fieldstone (linear RGB 0..1) and how common each is
_PALETTE = np.array([
    [0.70, 0.55, 0.33],  # ochre
    [0.56, 0.55, 0.53],  # grey
    [0.47, 0.36, 0.26],  # brown
    [0.60, 0.37, 0.27],  # reddish
    [0.73, 0.67, 0.56],  # pale beige
    [0.37, 0.36, 0.35],  # dark grey
], dtype=np.float32)
_PALETTE_P = np.array([0.22, 0.25, 0.20, 0.13, 0.12, 0.08])
_MORTAR = np.array([0.32, 0.27, 0.21], dtype=np.float32)


@dataclass
class SynthSample:
    """One synthetic structure.

    Attributes
    ----------
    input : PointCloud
        The eroded structure: a subset of ``truth`` (``extra["truth_index"]`` gives each
        point's index in ``truth``), with ``extra["surface"]`` and, with shadows, darkened
        colours and ``extra["shadow"]``.
    truth : PointCloud
        The complete structure, same sampling, true colours, ``extra["surface"]``.
    footprint : dict
        GeoJSON FeatureCollection with one Feature: the centre line (LineString for a wall,
        Polygon ring for a building or tower) with ``expected_height_m`` and ``ground_z``.
    """

    input: PointCloud
    truth: PointCloud
    footprint: dict


# ----------------------------------------------------------------------------- the plan


class _Path:
    """A wall's centre line: a polyline (open) or a polygon (closed, counter-clockwise).

    A point of the wall is ``start[i] + dir[i] * s + right[i] * w``: ``s`` runs along
    segment ``i`` (0..length[i]), ``w`` across the wall, positive on the right, which for a
    counter-clockwise ring is the outside. Faces at offset ``w`` meet at mitred corners.
    """

    def __init__(self, vertices: np.ndarray, closed: bool) -> None:
        v = np.asarray(vertices, dtype=np.float64)
        self.vertices = v
        self.closed = closed
        starts = v
        ends = np.roll(v, -1, axis=0) if closed else v[1:]
        if not closed:
            starts = v[:-1]
        seg = ends - starts
        self.start = starts
        self.length = np.hypot(seg[:, 0], seg[:, 1])
        self.dir = seg / self.length[:, None]
        self.right = np.column_stack([self.dir[:, 1], -self.dir[:, 0]])
        self.cum = np.concatenate([[0.0], np.cumsum(self.length)])
        k = len(seg)
        turn = np.zeros(k)  # turning angle at the start of each segment (left positive)
        for j in range(k):
            if j == 0 and not closed:
                continue
            a, b = self.dir[j - 1], self.dir[j]
            turn[j] = math.atan2(a[0] * b[1] - a[1] * b[0], a @ b)
        self.turn_start = turn
        self.turn_end = np.roll(turn, -1) if closed else np.append(turn[1:], 0.0)

    @property
    def total(self) -> float:
        return float(self.cum[-1])

    def face_layout(self, w: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-segment start extension and the cumulative face length at offset ``w``."""
        e0 = w * np.tan(self.turn_start / 2)
        e1 = w * np.tan(self.turn_end / 2)
        cum = np.concatenate([[0.0], np.cumsum(np.maximum(self.length + e0 + e1, 0.0))])
        return e0, cum

    def on_face(self, w_row: float, u: np.ndarray, w: np.ndarray | float):
        """Map face arc length ``u`` at offset ``w_row`` to (xy, S, unclamped S, segment)."""
        e0, cum = self.face_layout(w_row)
        i = np.clip(np.searchsorted(cum, u, side="right") - 1, 0, len(self.length) - 1)
        s = u - cum[i] - e0[i]
        xy = self.start[i] + self.dir[i] * s[:, None] + self.right[i] * np.reshape(w, (-1, 1))
        S = self.cum[i] + np.clip(s, 0.0, self.length[i])
        return xy, S, self.cum[i] + s, i

    def has_corners(self) -> bool:
        return bool(np.any(np.abs(self.turn_start) > math.radians(30)))

    def at(self, S: np.ndarray):
        """Centre-line point, direction and right normal at centre arc length ``S``."""
        S = np.asarray(S, dtype=np.float64)
        i = np.clip(np.searchsorted(self.cum, S, side="right") - 1, 0, len(self.length) - 1)
        s = S - self.cum[i]
        return self.start[i] + self.dir[i] * s[:, None], self.dir[i], self.right[i]


@dataclass(frozen=True)
class _Opening:
    """A trapezoidal opening: a doorway through the wall or a niche in its inner face."""

    S: float  # centre, along the centre line
    bottom: float  # width at the bottom
    top: float  # width at the top
    z0: float  # bottom height (0 for a doorway, the sill for a niche)
    height: float
    depth: float = 0.0  # niches only: how deep into the wall

    def half_width(self, z):
        t = np.clip((np.asarray(z) - self.z0) / self.height, 0.0, 1.0)
        return 0.5 * (self.bottom + (self.top - self.bottom) * t)

    def contains(self, S, z):
        S, z = np.asarray(S), np.asarray(z)
        inside = np.zeros(S.shape, dtype=bool)
        near = np.flatnonzero(np.abs(S - self.S) < 0.5 * max(self.bottom, self.top))
        Sn, zn = S[near], z[near]
        inside[near] = (zn >= self.z0) & (zn < self.z0 + self.height) & \
            (np.abs(Sn - self.S) < self.half_width(zn))
        return inside


@dataclass
class _Plan:
    kind: str
    path: _Path
    thickness: float
    knots_S: np.ndarray  # the design top height, piecewise linear in S
    knots_h: np.ndarray
    expected_height: float
    doors: list[_Opening] = field(default_factory=list)
    niches: list[_Opening] = field(default_factory=list)

    def height(self, S):
        return np.interp(S, self.knots_S, self.knots_h)

    def slope(self, S):
        d = 1e-3
        return (self.height(np.asarray(S) + d) - self.height(np.asarray(S) - d)) / (2 * d)

    @property
    def max_height(self) -> float:
        return float(self.knots_h.max())

    @property
    def max_slope(self) -> float:
        """The steepest slope of the design top (gables), rise over run."""
        run = np.maximum(np.diff(self.knots_S), 1e-9)
        return float(np.max(np.abs(np.diff(self.knots_h)) / run))


def _plan(kind: str, rng: np.random.Generator, size: float, height: float | None,
          thickness: float | None) -> _Plan:
    """Draw the design of one structure; ``size`` scales its horizontal extent."""
    t = float(thickness) if thickness is not None else None
    if kind == "wall":
        t = t if t is not None else rng.uniform(0.4, 1.0)
        h = float(height) if height is not None else rng.uniform(1.5, 4.5)
        length = rng.uniform(8.0, 16.0) * size
        if rng.random() < 0.5:  # one gentle bend
            a = rng.uniform(0.35, 0.65) * length
            bend = math.radians(rng.uniform(10.0, 25.0)) * rng.choice([-1.0, 1.0])
            vertices = [[0.0, 0.0], [a, 0.0],
                        [a + (length - a) * math.cos(bend), (length - a) * math.sin(bend)]]
        else:
            vertices = [[0.0, 0.0], [length, 0.0]]
        path = _Path(np.array(vertices), closed=False)
        return _Plan(kind, path, t, np.array([0.0, path.total]), np.array([h, h]), h)
    if kind == "building":
        t = t if t is not None else rng.uniform(0.5, 0.9)
        eave = float(height) if height is not None else rng.uniform(2.0, 3.6)
        length = rng.uniform(7.0, 12.0) * size
        width = min(rng.uniform(4.5, 7.0) * size, 0.8 * length)
        pitch = math.radians(rng.uniform(30.0, 42.0))
        rise = max(0.0, min(0.5 * width * math.tan(pitch), _MAX_HEIGHT - eave))
        path = _Path(np.array([[0.0, 0.0], [length, 0.0], [length, width], [0.0, width]]),
                     closed=True)
        c = path.cum  # 0, L, L+W, 2L+W, 2L+2W
        knots_S = np.array([c[0], c[1], c[1] + width / 2, c[2], c[3], c[3] + width / 2, c[4]])
        knots_h = np.array([eave, eave, eave + rise, eave, eave, eave + rise, eave])
        plan = _Plan(kind, path, t, knots_S, knots_h, eave)
        n_doors = 1 if length < 18.0 else 2
        walls = [0, 2] if n_doors == 2 else [int(rng.integers(0, 2)) * 2]
        for wall in walls:  # doorways in the long walls, away from the corners
            bottom = rng.uniform(0.8, 1.0)
            margin = t + bottom
            centre = c[wall] + rng.uniform(margin, length - margin)
            plan.doors.append(_Opening(centre, bottom, bottom * rng.uniform(0.7, 0.85), 0.0,
                                       min(rng.uniform(1.5, 1.85), eave - 0.4)))
        _add_niches(plan, rng, count=max(2, round(path.total / 5.0)))
        return plan
    if kind == "tower":
        t = t if t is not None else rng.uniform(0.5, 1.0)
        h = float(height) if height is not None else rng.uniform(3.0, 6.0)
        radius = max(rng.uniform(1.8, 3.5) * size, 0.75 * t + 0.3)
        n = max(48, math.ceil(2 * math.pi * radius / 0.15))
        angle = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        path = _Path(radius * np.column_stack([np.cos(angle), np.sin(angle)]), closed=True)
        plan = _Plan(kind, path, t, np.array([0.0, path.total]), np.array([h, h]), h)
        bottom = rng.uniform(0.7, 0.9)
        plan.doors.append(_Opening(rng.uniform(0, path.total - bottom) + bottom / 2, bottom,
                                   bottom * rng.uniform(0.7, 0.85), 0.0,
                                   min(rng.uniform(1.4, 1.7), h - 0.4)))
        _add_niches(plan, rng, count=int(rng.integers(0, 3)) + (radius > 2.5))
        return plan
    raise PirqaInputError(f"unknown structure kind {kind!r}; choose one of {', '.join(KINDS)}",
                          source="kind")


def _add_niches(plan: _Plan, rng: np.random.Generator, count: int) -> None:
    """Trapezoidal niches in the inner face, clear of doorways, corners and each other."""
    path, t = plan.path, plan.thickness
    depth_max = t - 0.15
    if depth_max < 0.1:
        return
    corners = path.cum[:-1] if path.has_corners() else np.array([])
    taken = [(d.S - d.bottom / 2 - 0.3, d.S + d.bottom / 2 + 0.3) for d in plan.doors]
    for _ in range(count * 10):
        if len(plan.niches) >= count:
            break
        bottom = rng.uniform(0.3, 0.45)
        height = rng.uniform(0.4, 0.6)
        sill = rng.uniform(0.8, 1.2)
        S = rng.uniform(0.0, path.total)
        if sill + height > float(plan.height(S)) - 0.25:
            continue
        lo, hi = S - bottom / 2 - 0.15, S + bottom / 2 + 0.15
        near_corner = corners.size and np.min(np.abs(
            (corners - S + path.total / 2) % path.total - path.total / 2)) < bottom / 2 + t
        if near_corner or any(lo < b and a < hi for a, b in taken):
            continue
        taken.append((lo, hi))
        plan.niches.append(_Opening(S, bottom, bottom * rng.uniform(0.7, 0.85), sill, height,
                                    min(rng.uniform(0.2, 0.3), depth_max)))


# ----------------------------------------------------------------------------- sampling


@dataclass
class _Samples:
    """Points of one surface patch before shading."""

    xy: np.ndarray  # (N, 2) float64, structure frame
    z: np.ndarray  # (N,) float64, above ground
    normal: np.ndarray  # (N, 3) float32, outward
    S: np.ndarray  # (N,) centre-line arc length (for the erosion profile)
    u: np.ndarray  # (N,) texture coordinates in metres
    v: np.ndarray
    layout: int  # which stone layout textures it
    surface: int  # OUTER, INNER, ...


def _grid(rng, a0: float, a1: float, b0: float, b1: float, p: float):
    """Stratified jittered samples of the rectangle [a0, a1] x [b0, b1], spacing ``p``."""
    na = max(int(math.ceil((a1 - a0) / p)), 0)
    nb = max(int(math.ceil((b1 - b0) / p)), 0)
    ia, ib = np.divmod(np.arange(na * nb), nb)
    a = a0 + (ia + rng.random(na * nb)) * p
    b = b0 + (ib + rng.random(na * nb)) * p
    keep = (a < a1) & (b < b1)
    return a[keep], b[keep]


def _columns(rng, u_max: float, top: Callable, p: float, chunk: int) -> Iterator:
    """Yield (u, z) samples of the region 0 <= u < u_max, 0 <= z < top(u), chunk by chunk."""
    n_col = int(math.ceil(u_max / p))
    u_mid = (np.arange(n_col) + 0.5) * p
    n_z = np.ceil(np.maximum(top(u_mid), 0.0) / p).astype(np.int64) + 1
    ends = np.cumsum(n_z)
    c0 = 0
    while c0 < n_col:
        c1 = int(np.searchsorted(ends, (ends[c0 - 1] if c0 else 0) + chunk, side="right"))
        c1 = min(max(c1, c0 + 1), n_col)
        counts = n_z[c0:c1]
        col = np.repeat(np.arange(c0, c1), counts)
        first = np.repeat(np.cumsum(counts) - counts, counts)
        j = np.arange(len(col)) - first
        u = (col + rng.random(len(col))) * p
        z = (j + rng.random(len(col))) * p
        keep = u < u_max
        yield u[keep], z[keep]
        c0 = c1


def _faces(plan: _Plan, rng, p: float) -> Iterator[_Samples]:
    """Both faces, with doorways cut out and niches pushed into the inner face."""
    path, t = plan.path, plan.thickness
    for side, surface in ((1.0, OUTER), (-1.0, INNER)):
        w = side * t / 2
        _, cum = path.face_layout(w)

        def top(u, w=w):
            return plan.height(path.on_face(w, u, w)[1])

        for u, z in _columns(rng, float(cum[-1]), top, p, _CHUNK):
            xy, S, _, i = path.on_face(w, u, w)
            keep = z < plan.height(S)
            for door in plan.doors:
                keep &= ~door.contains(S, z)
            xy, S, u, z, i = xy[keep], S[keep], u[keep], z[keep], i[keep]
            normal = np.zeros((len(u), 3), np.float32)
            normal[:, :2] = side * path.right[i]
            in_niche = np.zeros(len(u), dtype=bool)
            if surface == INNER:
                for niche in plan.niches:
                    inside = niche.contains(S, z)
                    xy[inside] += path.right[i[inside]] * niche.depth
                    in_niche |= inside
            if not in_niche.any():
                yield _Samples(xy, z, normal, S, u, z, layout=surface, surface=surface)
                continue
            for code, sel in ((surface, ~in_niche), (NICHE, in_niche)):
                yield _Samples(xy[sel], z[sel], normal[sel], S[sel], u[sel], z[sel],
                               layout=surface, surface=code)


def _top(plan: _Plan, rng, p: float) -> Iterator[_Samples]:
    """The top of the wall, row by row across the thickness (mitred at the corners)."""
    path, t = plan.path, plan.thickness
    # sloped tops (gables) get proportionally more samples, then thinned to the true area
    cos_min = 1.0 / math.sqrt(1.0 + plan.max_slope ** 2)
    pu = p * cos_min
    n_rows = int(math.ceil(t / p))
    for r in range(n_rows):
        w_row = -t / 2 + (r + 0.5) * p
        if w_row >= t / 2:
            break
        _, cum = path.face_layout(w_row)
        n = int(math.ceil(cum[-1] / pu))
        u = (np.arange(n) + rng.random(n)) * pu
        w = -t / 2 + (r + rng.random(n)) * p
        keep = (u < cum[-1]) & (w < t / 2)
        u, w = u[keep], w[keep]
        xy, S, S_free, _ = path.on_face(w_row, u, w)
        slope = plan.slope(S)
        keep = rng.random(len(u)) < cos_min * np.sqrt(1.0 + slope ** 2)
        xy, S, S_free, w, slope = xy[keep], S[keep], S_free[keep], w[keep], slope[keep]
        _, d, _ = path.at(S)
        normal = np.column_stack([-slope[:, None] * d, np.ones(len(S))])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        yield _Samples(xy, plan.height(S), normal.astype(np.float32), S, S_free, w,
                       layout=TOP, surface=TOP)


def _ends(plan: _Plan, rng, p: float) -> Iterator[_Samples]:
    """The two end faces of a free-standing wall."""
    path, t = plan.path, plan.thickness
    if path.closed:
        return
    for S_end, sign in ((0.0, -1.0), (path.total, 1.0)):
        w, z = _grid(rng, -t / 2, t / 2, 0.0, float(plan.height(S_end)), p)
        centre, d, right = path.at(np.full(len(w), S_end))
        normal = np.zeros((len(w), 3), np.float32)
        normal[:, :2] = sign * d
        yield _Samples(centre + right * w[:, None], z, normal, np.full(len(w), S_end),
                       w + (0.0 if sign < 0 else 1.5), z, layout=END, surface=END)


def _reveals(plan: _Plan, rng, p: float) -> Iterator[_Samples]:
    """Doorway jambs and lintel soffits; niche sides, sills and soffits."""
    path, t = plan.path, plan.thickness
    for k, door in enumerate(plan.doors):
        yield from _opening_sides(path, rng, p, door, -t / 2, t / 2, 3.0 * k, REVEAL)
        yield _opening_flat(path, rng, p, door, -t / 2, t / 2, door.height, -1.0, REVEAL)
    for k, niche in enumerate(plan.niches):
        w0, w1 = -t / 2, -t / 2 + niche.depth
        yield from _opening_sides(path, rng, p, niche, w0, w1, 3.0 * k, NICHE)
        yield _opening_flat(path, rng, p, niche, w0, w1, niche.z0, 1.0, NICHE)
        yield _opening_flat(path, rng, p, niche, w0, w1, niche.z0 + niche.height, -1.0, NICHE)


def _opening_sides(path: _Path, rng, p: float, o: _Opening, w0: float, w1: float,
                   u_shift: float, surface: int) -> Iterator[_Samples]:
    for sign in (-1.0, 1.0):
        w, z = _grid(rng, w0, w1, o.z0, o.z0 + o.height, p)
        S = o.S + sign * o.half_width(z)
        centre, d, right = path.at(S)
        normal = np.zeros((len(w), 3), np.float32)
        normal[:, :2] = -sign * d  # the jamb faces the opening's centre
        yield _Samples(centre + right * w[:, None], z, normal, S,
                       w + u_shift + (0.0 if sign < 0 else 1.5), z, layout=surface,
                       surface=surface)


def _opening_flat(path: _Path, rng, p: float, o: _Opening, w0: float, w1: float, z: float,
                  up: float, surface: int) -> _Samples:
    """The horizontal face of an opening at height ``z`` (soffit: up=-1, sill: up=+1)."""
    half = float(o.half_width(z))
    S, w = _grid(rng, o.S - half, o.S + half, w0, w1, p)
    centre, _, right = path.at(S)
    normal = np.zeros((len(S), 3), np.float32)
    normal[:, 2] = up
    # texture: (S, w), the sills shifted away from the soffits so their stones differ
    return _Samples(centre + right * w[:, None], np.full(len(S), z), normal, S, S,
                    w + (0.0 if up < 0 else 2.0), layout=surface, surface=surface)


def _surface_area(plan: _Plan) -> float:
    """The area of all surfaces of the complete structure, square metres (for sizing)."""
    path, t = plan.path, plan.thickness
    area = 0.0
    for w in (t / 2, -t / 2):
        _, cum = path.face_layout(w)
        u = np.arange(0.0, cum[-1], 0.01) + 0.005
        area += float(plan.height(path.on_face(w, u, w)[1]).sum()) * 0.01
    S = np.arange(0.0, path.total, 0.01) + 0.005
    area += t * float(np.sqrt(1.0 + plan.slope(S) ** 2).sum()) * 0.01
    if not path.closed:
        area += t * float(plan.height(0.0) + plan.height(path.total))
    for door in plan.doors:
        area += 2.0 * t * door.height + t * door.top - 2.0 * 0.5 * (
            door.bottom + door.top) * door.height
    for niche in plan.niches:
        area += 2.0 * niche.depth * niche.height + niche.depth * (niche.bottom + niche.top)
    return area


# ----------------------------------------------------------------------------- texture


class _Noise:
    """Smooth value noise in [0, 1): a random periodic lattice, smoothstep-interpolated."""

    _SIZE = 256  # lattice period in cells (a power of two: wrap with a bit mask)

    def __init__(self, rng: np.random.Generator, cell: float) -> None:
        n = self._SIZE
        table = rng.random((n, n)).astype(np.float32)
        # one extra row and column, copies of the first, so neighbours need no wrapping
        self.flat = np.pad(table, ((0, 1), (0, 1)), mode="wrap").ravel()
        self.scale = np.float32(1.0 / cell)

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        n = self._SIZE
        x = np.asarray(u, dtype=np.float32) * self.scale
        y = np.asarray(v, dtype=np.float32) * self.scale
        fx = np.floor(x)
        fy = np.floor(y)
        tx = x - fx
        ty = y - fy
        tx *= tx * (3 - 2 * tx)
        ty *= ty * (3 - 2 * ty)
        i00 = (fy.astype(np.int32) & (n - 1)) * (n + 1) + (fx.astype(np.int32) & (n - 1))
        t = self.flat
        a = t.take(i00)
        b = t.take(i00 + 1)
        c = t.take(i00 + (n + 1))
        d = t.take(i00 + (n + 2))
        a += (b - a) * tx
        c += (d - c) * tx
        a += (c - a) * ty
        return a


class _Masonry:
    """Coursed fieldstone on one surface: which stone each (u, v) falls on, and its look.

    Courses of irregular height run along ``u``. Course ``c`` has a typical stone length
    ``L[c]``; its stone ends sit at ``(j + delta[c, j]) * L[c]`` with ``|delta| < 0.35``, so
    stones are 0.3 to 1.7 typical lengths long and the stone under a point is found in
    constant time (no search). Stones have rounded corners, are inset from the course lines
    and tilted by random amounts, and the course lines and stone ends wobble with smooth
    noise, so that no joint is straight. Everything is float32.
    """

    def __init__(self, rng: np.random.Generator, u0: float, u1: float, v0: float, v1: float,
                 course: tuple[float, float] = (0.12, 0.36),
                 length: tuple[float, float] = (0.25, 0.45)) -> None:
        margin = 1.0
        heights = rng.uniform(*course, int((v1 - v0 + 2 * margin) / course[0]) + 2)
        self.course_lo = (v0 - margin + np.concatenate([[0.0], np.cumsum(heights)[:-1]]))
        self.course_lo = self.course_lo.astype(np.float32)
        self.course_h = heights.astype(np.float32)
        n_courses = len(heights)
        self.u0 = np.float32(u0 - margin)
        self.stone_len = rng.uniform(*length, n_courses).astype(np.float32)
        self.per_course = int((u1 - u0 + 2 * margin) / length[0]) + 3
        n = n_courses * self.per_course
        self.ends = rng.uniform(-0.35, 0.35, n + 1).astype(np.float32)  # delta of each end
        half_h = np.repeat(self.course_h, self.per_course) / 2
        colour = _PALETTE[rng.choice(len(_PALETTE), n, p=_PALETTE_P)].astype(np.float64)
        colour = colour * rng.uniform(0.8, 1.15, (n, 1)) + rng.normal(0, 0.012, (n, 3))
        # one row per stone, gathered at once: see the column names in shade()
        self.stones = np.column_stack([
            rng.uniform(0.0, 0.4, n) * half_h,  # inset from the course's bottom
            rng.uniform(0.0, 0.4, n) * half_h,  # inset from its top
            rng.normal(0.0, 0.12, n),  # tilt: fieldstones are seldom laid level
            rng.uniform(0.04, 0.12, n),  # corner radius
            rng.uniform(0.006, 0.016, n),  # mortar joint half width
            rng.uniform(-0.012, 0.045, n),  # bulge out of the surface
            rng.normal(0.0, 0.06, n),  # erosion jitter of the stone's height
            colour[:, 0], colour[:, 1], colour[:, 2],
        ]).astype(np.float32)
        self.wobble_u = _Noise(rng, 0.16)
        self.wobble_v = _Noise(rng, 0.2)
        self.mottle = _Noise(rng, 0.07)
        self.grain = _Noise(rng, 0.015)

    def shade(self, rng: np.random.Generator, u: np.ndarray, v: np.ndarray):
        """Return colour (N, 3), relief along the normal (N,), stone centre height, mortar."""
        u = np.asarray(u, dtype=np.float32)
        v = np.asarray(v, dtype=np.float32)
        vw = v + np.float32(0.09) * (self.wobble_v(u + 17.0, v) - np.float32(0.5))
        c = np.searchsorted(self.course_lo, vw, side="right") - 1
        np.clip(c, 0, len(self.course_lo) - 1, out=c)
        length = self.stone_len[c]
        x = (u - self.u0 + np.float32(0.08) * (self.wobble_u(u, v) - np.float32(0.5))) / length
        j = np.clip(np.rint(x).astype(np.int64), 1, self.per_course - 2)
        base = c * self.per_course
        before = x < j + self.ends[base + j]
        j -= before  # the stone between ends j and j + 1
        k = base + j
        st = self.stones[k]
        inset_lo, inset_hi, tilt, radius, joint, bulge, jitter = st[:, :7].T
        left = j + self.ends[k]
        right = j + 1 + self.ends[k + 1]
        half_u = np.maximum((right - left) * length / 2, np.float32(0.01))
        du = (x - (left + right) / 2) * length
        lo = self.course_lo[c] + inset_lo
        hi = self.course_lo[c] + self.course_h[c] - inset_hi
        half_v = np.maximum((hi - lo) / 2, np.float32(0.01))
        rad = np.minimum(radius, np.minimum(half_u, half_v))
        qx = np.abs(du) - (half_u - rad)
        qy = np.abs(vw - (lo + hi) / 2 - tilt * du) - (half_v - rad)
        px = np.maximum(qx, 0)
        py = np.maximum(qy, 0)
        sdf = np.sqrt(px * px + py * py) + np.minimum(np.maximum(qx, qy), 0) - rad
        grain = self.grain(u, v) - np.float32(0.5)
        inside = -sdf - joint * (1 + np.float32(0.6) * grain)
        mortar = inside <= 0
        depth = np.maximum(inside, 0)
        relief = np.where(mortar, np.float32(-0.012) - np.float32(0.008) * grain,
                          bulge * (1 - np.exp(depth * np.float32(-25.0)))
                          + np.float32(0.003) * grain)
        mottle = self.mottle(u, v)
        shade = (np.float32(0.88) + np.float32(0.24) * mottle) * \
            np.minimum(np.float32(1), np.float32(0.8) + depth * np.float32(0.2 / 0.015))
        shade += rng.random(len(u), dtype=np.float32) * np.float32(0.06) - np.float32(0.03)
        colour = st[:, 7:10] * shade[:, None]
        mortar_colour = _MORTAR * (np.float32(1.1) - np.float32(0.3) * mottle)[:, None]
        colour[mortar] = mortar_colour[mortar]
        stone_v = (lo + hi) / 2 + jitter
        return np.clip(colour, 0, 1, out=colour), relief, stone_v, mortar


# ----------------------------------------------------------------------------- erosion


class _Erosion:
    """Vertically unbalanced loss: a remaining-height profile along S, plus holes."""

    def __init__(self, rng: np.random.Generator, plan: _Plan) -> None:
        total = plan.path.total
        self.step = 0.01
        self.S = np.arange(0.0, total + self.step, self.step)
        closed = plan.path.closed
        mode = "wrap" if closed else "reflect"

        def smooth(corr: float) -> np.ndarray:
            """Stationary smooth noise of unit variance and correlation length ``corr``."""
            from scipy.ndimage import gaussian_filter1d  # scipy loads only when sampling

            sigma = corr / self.step
            x = gaussian_filter1d(rng.normal(size=len(self.S)), sigma, mode=mode)
            return x * math.sqrt(2.0 * math.sqrt(math.pi) * sigma)

        # the remaining share of the design height: a smooth random profile, rarely above
        # 85 % or below 30 % except on collapsed and intact stretches
        frac = np.clip(rng.uniform(0.45, 0.6) + 0.18 * smooth(rng.uniform(1.5, 3.5)), 0.3, 0.85)
        wide = min(2.2, 0.12 * total)
        for _ in range(max(1, rng.poisson(total / 12.0))):  # collapsed stretches
            frac = np.minimum(frac, self._dip(rng, total, rng.uniform(0.08, 0.35), closed,
                                              width=(0.25 * wide, wide)))
        wide = min(1.0, 0.08 * total)
        for _ in range(1 + rng.poisson(total / 30.0)):  # a few stretches left intact
            frac = np.maximum(frac, -self._dip(rng, total, -1.12, closed,
                                               width=(0.3 * wide, wide)))
        frac = np.clip(frac, 0.03, 1.12)
        ragged = 0.07 * smooth(0.25) + 0.03 * smooth(0.06)
        h = plan.height(self.S)
        self.remaining = np.minimum(h, frac * h + ragged)
        self.intact = frac * h + ragged >= h
        self.holes = _Noise(rng, 0.3)
        self.hole_detail = _Noise(rng, 0.08)
        self.height_scale = plan.max_height

    def _dip(self, rng, total: float, level: float, closed: bool,
             width: tuple[float, float] = (0.5, 2.2)) -> np.ndarray:
        """A profile equal to ``level`` over a random stretch, ramping to +inf outside."""
        centre = rng.uniform(0.0, total)
        half = rng.uniform(*width)
        d = np.abs(self.S - centre)
        if closed:
            d = np.minimum(d, total - d)
        ramp = np.clip((d - half) / 0.4, 0.0, None)
        return level + 4.0 * ramp ** 2

    def remaining_at(self, S: np.ndarray) -> np.ndarray:
        return np.interp(S, self.S, self.remaining)

    def keep(self, s: _Samples, stone_v: np.ndarray, mortar: np.ndarray) -> np.ndarray:
        """Which samples survive erosion."""
        r = self.remaining_at(s.S)
        if s.layout in (OUTER, INNER):  # the faces and niche backs, textured in (u, z)
            # whole stones go: a stone survives when its centre lies below the remaining top
            keep = np.where(mortar, s.z < r, stone_v < r)
        elif s.surface == TOP:
            keep = np.interp(s.S, self.S, self.intact.astype(np.float64)) > 0.5
        else:
            keep = s.z < r
        # scattered holes, far more frequent high up
        rel = np.clip(s.z / self.height_scale, 0.0, 1.0)
        hole = 0.7 * self.holes(s.u, s.v) + 0.3 * self.hole_detail(s.u, s.v)
        keep &= hole < 0.74 - 0.16 * rel
        return keep


# ----------------------------------------------------------------------------- assembly


def make_structure(kind: str, seed: int, *, n_points: int | None = None,
                   height_m: float | None = None, thickness_m: float | None = None,
                   shadows: bool = False) -> SynthSample:
    """Make one synthetic eroded structure and its ground truth.

    Parameters
    ----------
    kind
        ``"wall"`` (free-standing, straight or with one bend), ``"building"`` (rectangular,
        gable end walls, doorways, niches) or ``"tower"`` (round, a doorway, niches).
    seed
        Everything is drawn from it: the same arguments give the same sample.
    n_points
        About how many points the *truth* (complete structure) should have. The plan is
        first scaled horizontally (0.5x to 3x), then the sampling density changes. ``None``:
        the natural size at one point per 2 cm x 2 cm.
    height_m, thickness_m
        The intact design height (eave height for buildings) and wall thickness; drawn in
        1.5-6 m and 0.4-1.0 m when not given.
    shadows
        Darken random patches of the input and flag them in ``extra["shadow"]``.

    Returns
    -------
    SynthSample
        ``input`` (eroded), ``truth`` (complete) and ``footprint`` (GeoJSON).
    """
    kind = str(kind)
    if kind not in KINDS:
        raise PirqaInputError(f"unknown structure kind {kind!r}; choose one of "
                              f"{', '.join(KINDS)}", source="kind")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise PirqaInputError(f"seed must be a non-negative integer, got {seed!r}",
                              source="seed")
    if n_points is not None and not 1_000 <= int(n_points) <= 200_000_000:
        raise PirqaInputError(f"n_points must be between 1,000 and 200,000,000, got "
                              f"{n_points!r}", source="n_points")
    _check_range("height_m", height_m, _HEIGHT_LIMITS)
    _check_range("thickness_m", thickness_m, _THICKNESS_LIMITS)

    def stream(k: int) -> np.random.Generator:
        return np.random.default_rng([int(seed), KINDS.index(kind), k])

    plan = _plan(kind, stream(0), 1.0, height_m, thickness_m)
    spacing = SPACING
    if n_points is not None:
        size = float(np.clip(n_points * SPACING ** 2 / _surface_area(plan), *_SIZE_RANGE))
        if size != 1.0:
            plan = _plan(kind, stream(0), size, height_m, thickness_m)
        spacing = math.sqrt(_surface_area(plan) / n_points)

    place = stream(1)
    angle = place.uniform(0.0, 2 * math.pi)
    offset = np.array([700_000.0 + place.uniform(0, 20_000),
                       8_500_000.0 + place.uniform(0, 20_000)])
    ground_z = round(float(place.uniform(3_300.0, 4_200.0)), 2)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    erosion = _Erosion(stream(2), plan)
    sample_rng, shade_rng = stream(3), stream(4)
    layouts: dict[int, _Masonry] = {}
    shadow_noise = _Noise(stream(5), 0.9)
    shadow_level = stream(6).uniform(0.35, 0.5)

    parts: dict[str, list[np.ndarray]] = {k: [] for k in
                                          ("xyz", "rgb", "surface", "keep", "shadow")}
    patches = itertools.chain(_faces(plan, sample_rng, spacing), _top(plan, sample_rng, spacing),
                              _ends(plan, sample_rng, spacing),
                              _reveals(plan, sample_rng, spacing))
    for s in patches:
        if len(s.z) == 0:
            continue
        if s.layout not in layouts:
            layouts[s.layout] = _layout_for(stream(10 + s.layout), plan, s.layout)
        colour, relief, stone_v, mortar = layouts[s.layout].shade(shade_rng, s.u, s.v)
        keep = erosion.keep(s, stone_v, mortar)
        shift = s.normal * relief[:, None]
        xy = (s.xy + shift[:, :2]) @ rot.T + offset
        parts["xyz"].append(np.column_stack([xy, s.z + shift[:, 2] + ground_z]))
        parts["rgb"].append(colour)
        parts["surface"].append(np.full(len(s.z), s.surface, np.uint8))
        parts["keep"].append(keep)
        if shadows:
            parts["shadow"].append(shadow_noise(s.u + 100.0 * s.layout, s.v) > 0.66)
    world = np.concatenate(parts.pop("xyz"))
    arrays = {k: np.concatenate(v) for k, v in parts.items() if v}
    truth_extra = {"surface": arrays["surface"]}
    if shadows:
        truth_extra["shadow"] = arrays["shadow"]
    truth = PointCloud.from_world(world, colors=arrays["rgb"], crs=CRS, extra=truth_extra)
    del world
    index = np.flatnonzero(arrays["keep"])
    eroded = truth.subset(index)
    eroded.extra["truth_index"] = index.astype(np.int64)
    if shadows and eroded.colors is not None:
        dark = eroded.extra["shadow"]
        eroded.colors[dark] *= np.float32(shadow_level)
    return SynthSample(input=eroded, truth=truth,
                       footprint=_footprint(plan, rot, offset, ground_z, spacing, seed))


def _check_range(name: str, value, limits: tuple[float, float]) -> None:
    if value is None:
        return
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise PirqaInputError(f"{name} must be a number, got {value!r}", source=name) from None
    if not limits[0] <= number <= limits[1]:
        raise PirqaInputError(f"{name} must be between {limits[0]} and {limits[1]} m, got "
                              f"{number}", source=name)


def _layout_for(rng: np.random.Generator, plan: _Plan, layout: int) -> _Masonry:
    """The stone layout of one family of surfaces, covering its texture coordinates."""
    path, t = plan.path, plan.thickness
    if layout in (OUTER, INNER):
        return _Masonry(rng, 0.0, path.total + 4 * t, 0.0, plan.max_height)
    if layout == TOP:  # stones seen from above: 2-4 across the thickness
        return _Masonry(rng, -t, path.total + t, -t / 2, t / 2, course=(0.12, 0.3),
                        length=(0.2, 0.5))
    # wall ends, doorway and niche reveals: small patches, shifted apart along u
    n_open = len(plan.doors) + len(plan.niches)
    return _Masonry(rng, -t - 1.0, max(path.total, 3.0 * n_open + 3.0), -t - 1.0,
                    plan.max_height + 3.0)


def _footprint(plan: _Plan, rot: np.ndarray, offset: np.ndarray, ground_z: float,
               spacing: float, seed: int) -> dict:
    coords = (plan.path.vertices @ rot.T + offset).tolist()
    if plan.path.closed:
        geometry = {"type": "Polygon", "coordinates": [coords + [coords[0]]]}
    else:
        geometry = {"type": "LineString", "coordinates": coords}
    props = {
        "expected_height_m": round(float(plan.expected_height), 4),
        "ground_z": ground_z,
        "kind": plan.kind,
        "thickness_m": round(float(plan.thickness), 4),
        "max_height_m": round(plan.max_height, 4),
        "doorways": len(plan.doors),
        "niches": len(plan.niches),
        "sample_spacing_m": round(spacing, 5),
        "seed": int(seed),
    }
    return {"type": "FeatureCollection",
            "name": f"synthetic {plan.kind} {seed}",
            "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32718"}},
            "features": [{"type": "Feature", "geometry": geometry, "properties": props}]}


def make_survey(count: int, *, kind: str = "wall", seed: int = 11, spacing: float = 30.0,
                n_points: int = 40_000, height_m: float | None = 1.5,
                origin: tuple[float, float, float] = (500_000.0, 8_600_000.0, 3_200.0)
                ) -> tuple[PointCloud, list[dict]]:
    """A synthetic drone survey: ``count`` eroded structures (seeds ``seed``, ``seed + 1``,
    ...) on a square grid ``spacing`` metres apart, each structure's lowest corner at its
    grid node from ``origin`` (EPSG:32718 coordinates), as one cloud.

    Returns the survey's input cloud and each structure's footprint, moved with it (a
    FeatureCollection of one Feature with ``expected_height_m`` and ``ground_z``).
    """
    import json

    side = max(1, math.ceil(math.sqrt(count)))
    worlds: list[np.ndarray] = []
    colors: list[np.ndarray] = []
    footprints: list[dict] = []
    for i in range(count):
        sample = make_structure(kind, seed + i, n_points=n_points, height_m=height_m)
        world = sample.input.world()
        assert sample.input.colors is not None  # every synthetic point has a colour
        shift = (np.asarray(origin) + [spacing * (i % side), spacing * (i // side), 0.0]
                 - world.min(axis=0))
        worlds.append(world + shift)
        colors.append(sample.input.colors)
        fp = json.loads(json.dumps(sample.footprint, default=float))
        feature = fp["features"][0]
        geometry = feature["geometry"]
        if geometry["type"] == "LineString":
            geometry["coordinates"] = [[x + shift[0], y + shift[1]]
                                       for x, y in geometry["coordinates"]]
        else:
            geometry["coordinates"] = [[[x + shift[0], y + shift[1]] for x, y in ring]
                                       for ring in geometry["coordinates"]]
        props = feature["properties"]
        feature["properties"] = {"expected_height_m": props["expected_height_m"],
                                 "ground_z": float(props["ground_z"] + shift[2])}
        footprints.append(fp)
    cloud = PointCloud.from_world(np.concatenate(worlds), colors=np.concatenate(colors),
                                  crs="EPSG:32718")
    return cloud, footprints
