"""MCOP projection: a structure's points -> a 5-channel MCOP image (DESIGN.md §1).

Pure geometry: arrays and small dataclasses in, an :class:`McopImage` out; no files.
``project_cloud`` validates its input, builds the base curve, a ground-plane lookup of the
nearest curve segment, estimates what the footprint leaves open (ground, face offsets,
guide), then runs one Numba pass over the points (:mod:`pirqa.mcop._kernels`).
``project_reference`` is the slow, obvious NumPy version the tests compare against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from pirqa.cloud import PointCloud
from pirqa.errors import FootprintError, PirqaInputError
from pirqa.mcop import _kernels
from pirqa.mcop.camera import TurnShape, rotation_channel, turn_rows_for_heights, turn_shape
from pirqa.mcop.footprint import BaseCurve, Footprint, base_curve, outside_message
from pirqa.mcop.image import McopImage, PathLayout
from pirqa.mcop.units import METRES, Units

STANDARD_HEIGHTS = (256, 384)
_REACH = 3.0  # metres from the base curve that the lookup grid covers
_ESTIMATE_POINTS = 400_000  # points the estimates (ground, faces, guide) look at, at most


@dataclass(frozen=True)
class Lookup:
    """Ground-plane raster: the nearest base-curve segment of each cell (-1: out of reach)."""

    grid: np.ndarray
    x0: float
    y0: float
    cell: float
    vertices: np.ndarray
    cum: np.ndarray
    closed: bool
    table: np.ndarray  # per segment, for the kernels (``_kernels.segment_table``)


def build_lookup(curve: BaseCurve, *, reach: float = _REACH, max_cells: int = 60_000_000
                 ) -> Lookup:
    """Rasterise the base curve's neighbourhood: each cell within ``reach`` gets the index of
    the nearest segment (a Euclidean distance transform from the rasterised curve).

    Cells are four segments wide: the kernels start from the cell's segment and find the
    point's own (along a straight run directly, round a corner by walking), so a finer
    raster would only cost time (the results are the same at two segments).
    """
    vertices = curve.vertices
    cum = np.arange(len(vertices), dtype=np.float64) * curve.spacing
    lo = vertices.min(axis=0) - reach
    hi = vertices.max(axis=0) + reach
    cell = 4 * curve.spacing
    while math.prod(np.ceil((hi - lo) / cell)) > max_cells:
        cell *= 1.5
    nx, ny = (int(v) for v in np.ceil((hi - lo) / cell))
    s = np.arange(0.0, cum[-1], min(cell, curve.spacing) / 4)
    k = np.minimum((s / curve.spacing).astype(np.int64), curve.width - 1)
    frac = (s - cum[k]) / curve.spacing
    pts = vertices[k] + frac[:, None] * (vertices[k + 1] - vertices[k])
    ix = np.clip(((pts[:, 0] - lo[0]) / cell).astype(np.int64), 0, nx - 1)
    iy = np.clip(((pts[:, 1] - lo[1]) / cell).astype(np.int64), 0, ny - 1)
    seeds = np.ones((ny, nx), dtype=bool)
    seeds[iy, ix] = False
    segment = np.full((ny, nx), -1, dtype=np.int32)
    segment[iy, ix] = k
    dist, (near_y, near_x) = ndimage.distance_transform_edt(seeds, return_indices=True)
    grid = segment[near_y, near_x]
    del near_y, near_x
    grid[dist * cell > reach] = -1
    return Lookup(grid=grid, x0=float(lo[0]), y0=float(lo[1]), cell=float(cell),
                  vertices=vertices, cum=cum, closed=curve.closed,
                  table=_kernels.segment_table(vertices, curve.closed))


def curve_coordinates(xyz: np.ndarray, lookup: Lookup) -> tuple[np.ndarray, np.ndarray]:
    """Arc length ``s`` (-1 out of reach) and signed offset ``u`` of each point, (N,) each."""
    return _kernels.curve_coords(np.ascontiguousarray(xyz, dtype=np.float32), lookup.grid,
                                 lookup.x0, lookup.y0, lookup.cell, lookup.vertices, lookup.cum,
                                 lookup.closed, lookup.table)


# --------------------------------------------------------------------------- estimation


def _fill_columns(values: np.ndarray, closed: bool) -> np.ndarray:
    """Fill NaN columns by linear interpolation (periodic for a ring)."""
    ok = np.isfinite(values)
    if ok.all() or not ok.any():
        return np.where(ok, values, 0.0) if not ok.any() else values
    idx = np.arange(len(values))
    if closed:
        return np.interp(idx, idx[ok], values[ok], period=len(values))
    return np.interp(idx, idx[ok], values[ok])


def _smooth(values: np.ndarray, window: int, closed: bool, kind: str) -> np.ndarray:
    window = max(1, int(window) | 1)
    mode = "wrap" if closed else "nearest"
    if kind == "median":
        return ndimage.median_filter(values, size=window, mode=mode)
    if kind == "max":
        return ndimage.maximum_filter1d(values, size=window, mode=mode)
    return ndimage.uniform_filter1d(values, size=window, mode=mode)


# The estimates' own lengths are metres: for a cloud in other units they are converted with
# ``units`` (a band of 1.5 m is 4.92 ft).


def estimate_ground(col: np.ndarray, u: np.ndarray, z: np.ndarray, width: int, *,
                    spacing: float, closed: bool, units: Units = METRES) -> np.ndarray:
    """Per-column ground height: the lowest points near the curve, median-smoothed over 1 m."""
    h = 1.0 / units.horizontal
    low = _kernels.column_extreme(col, z, np.abs(u) < 1.5 * h, width, False)
    low[~np.isfinite(low)] = np.nan
    low = _fill_columns(low, closed)
    return _smooth(low, round(h / spacing), closed, "median")


def estimate_face_offsets(u: np.ndarray, v: np.ndarray, units: Units = METRES
                          ) -> tuple[float, float]:
    """Distances from the base curve to the near (left) and far face: high quantiles of the
    points' offsets on each side, above the ground band."""
    h, up = 1.0 / units.horizontal, 1.0 / units.vertical
    body = (v > 0.15 * up) & (np.abs(u) < 1.5 * h)
    left, right = u[body & (u > 0)], -u[body & (u < 0)]
    a = float(np.quantile(left, 0.995)) if len(left) > 20 else 0.05 * h
    b = float(np.quantile(right, 0.995)) if len(right) > 20 else 0.05 * h
    return float(np.clip(a, 0.02 * h, 1.5 * h)), float(np.clip(b, 0.02 * h, 1.5 * h))


def estimate_guide(col: np.ndarray, u: np.ndarray, v: np.ndarray, width: int, *,
                   spacing: float, closed: bool, face: float,
                   units: Units = METRES) -> np.ndarray:
    """Expected height per column from the highest observed points along the footprint:
    the per-column maximum, spread over 1.5 m either side (eroded stretches take their
    neighbours' height) and averaged over 1 m."""
    h, up = 1.0 / units.horizontal, 1.0 / units.vertical
    top = _kernels.column_extreme(col, v, (np.abs(u) <= face + 0.1 * h) & (v > 0), width, True)
    top[~np.isfinite(top)] = np.nan
    top = _fill_columns(top, closed)
    top = _smooth(top, round(3.0 * h / spacing), closed, "max")
    top = _smooth(top, round(h / spacing), closed, "mean")
    return np.maximum(top, 0.3 * up)


@dataclass(frozen=True)
class GuideProfile:
    """A drawn outline of the expected height: heights at distances along the footprint
    (metres from its first vertex), linearly interpolated, held flat beyond the ends."""

    distances_m: tuple[float, ...]
    heights_m: tuple[float, ...]

    @classmethod
    def per_metre(cls, heights: Sequence[float]) -> GuideProfile:
        return cls(tuple(float(i) for i in range(len(heights))), tuple(map(float, heights)))

    def __post_init__(self) -> None:
        d = np.asarray(self.distances_m, dtype=np.float64)
        h = np.asarray(self.heights_m, dtype=np.float64)
        if d.shape != h.shape or d.ndim != 1 or not len(d):
            raise PirqaInputError("a guide outline needs as many distances as heights, at "
                                  "least one of each", source="guide")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(h))) or np.any(h <= 0) \
                or np.any(np.diff(d) <= 0):
            raise PirqaInputError("a guide outline needs increasing distances and positive "
                                  "heights", source="guide")


def parse_guide(obj):
    """A guide as a client sends it: a number, a list of heights along the footprint,
    ``{"height_m": h}``, ``{"per_metre": [...]}`` or ``{"outline": [[d, h], ...]}``."""
    if obj is None or isinstance(obj, int | float | GuideProfile):
        return obj
    if isinstance(obj, list | tuple):
        return [float(x) for x in obj]
    if isinstance(obj, dict):
        if "height_m" in obj:
            return float(obj["height_m"])
        if "per_metre" in obj:
            return GuideProfile.per_metre(obj["per_metre"])
        if "outline" in obj:
            try:
                d, h = zip(*obj["outline"], strict=True)
            except (TypeError, ValueError):
                raise PirqaInputError("a guide outline is a list of [distance_m, height_m] "
                                      "pairs", source="guide") from None
            return GuideProfile(tuple(map(float, d)), tuple(map(float, h)))
    raise PirqaInputError("the guide must be a height in metres, a list of heights, or an "
                          "object with height_m, per_metre or outline", source="guide")


def _along_footprint(curve: BaseCurve, footprint: Footprint) -> np.ndarray:
    """Each base column's distance along the footprint from its first vertex, metres."""
    s = (np.arange(curve.width) + 0.5) * curve.spacing
    if curve.closed:
        return curve.length - s if curve.reversed else s
    return np.clip(s - curve.extension, 0, None)


def guide_heights(guide, footprint: Footprint, curve: BaseCurve) -> np.ndarray | None:
    """Per-column heights from a user guide: one number, heights at equally spaced
    positions along the footprint (first vertex to last), or a :class:`GuideProfile`.
    None if there is no guide."""
    if guide is None:
        if footprint.expected_height_m is None:
            return None
        guide = footprint.expected_height_m
    if isinstance(guide, GuideProfile):
        return np.interp(_along_footprint(curve, footprint), guide.distances_m,
                         guide.heights_m)
    values = np.atleast_1d(np.asarray(guide, dtype=np.float64))
    if values.ndim != 1 or not len(values) or not np.all(np.isfinite(values)) \
            or np.any(values <= 0):
        raise PirqaInputError("the guide must be one positive height or a list of positive "
                              "heights along the footprint", source="guide")
    if len(values) == 1:
        return np.full(curve.width, values[0])
    s = (np.arange(curve.width) + 0.5) * curve.spacing
    if curve.closed:
        frac = s / curve.length
        if curve.reversed:
            frac = 1.0 - frac
        return np.interp(frac, np.linspace(0, 1, len(values) + 1), np.append(values, values[0]))
    inner = curve.length - 2 * curve.extension
    frac = np.clip((s - curve.extension) / max(inner, 1e-9), 0, 1)
    return np.interp(frac, np.linspace(0, 1, len(values)), values)


# --------------------------------------------------------------------------- projection


@dataclass(frozen=True)
class Camera:
    """Everything the kernel needs besides the points (image columns: path a, then b)."""

    lookup: Lookup
    curve: BaseCurve
    ground: np.ndarray  # (W_base,) local z
    guide: np.ndarray  # (2 W_base,)
    turn_rows: np.ndarray  # (2 W_base,) int
    start_u: np.ndarray  # (2 W_base,)
    shape: TurnShape
    pixel_size: float
    height_px: int
    faces: tuple[float, float]
    sizing: str = "none"  # what plan_camera chose to hold the guide (ImageSize.chosen)


def plan_camera(cloud: PointCloud, footprint: Footprint, *, pixel_size: float | None = None,
                height_px: int | None = None, guide=None, camera_distance: float = 0.25,
                corner_radius: float = 0.5, end_extension: float = 1.0,
                units: Units = METRES) -> Camera:
    """Build the base curve and lookup, estimate ground, faces and guide, size the image.

    The image holds the whole guided height, up the face and over the top; what is left
    unset is chosen so that it does (:func:`size_image`), and a size the caller set that
    cannot hold it is refused. The choice is kept in ``Camera.sizing``. Lengths are in the
    cloud's ``units`` (:func:`pirqa.mcop.units.cloud_frame` converts metre settings).
    """
    if pixel_size is not None and not (
            MIN_PIXEL_SIZE <= round(pixel_size * units.horizontal, 9) <= MAX_PIXEL_SIZE):
        raise PirqaInputError(f"pixel size must be between {MIN_PIXEL_SIZE} and "
                              f"{MAX_PIXEL_SIZE} m, got {pixel_size * units.horizontal:g}",
                              source="--pixel-size")
    if height_px is not None and not (MIN_HEIGHT_PX <= int(height_px) <= MAX_HEIGHT_PX):
        raise PirqaInputError(f"image height must be {MIN_HEIGHT_PX}..{MAX_HEIGHT_PX} pixels, "
                              f"got {height_px}", source="--height-px")
    p = DEFAULT_PIXEL_SIZE if pixel_size is None else float(pixel_size)
    for _ in range(4):
        est = _estimate(cloud, footprint, pixel_size=p, guide=guide,
                        corner_radius=corner_radius, end_extension=end_extension, units=units)
        shape = turn_shape(pixel_size=p, camera_distance=camera_distance,
                           top_width=est.faces[0] + est.faces[1])
        guide2 = np.concatenate([est.heights, est.heights[::-1]])
        size = size_image(float(np.max(guide2)), pixel_size=p,
                          height_px=None if height_px is None else int(height_px),
                          pixel_size_given=pixel_size is not None, shape=shape,
                          camera_distance=camera_distance,
                          top_width=est.faces[0] + est.faces[1], units=units)
        if size.pixel_size == p:
            break
        # a coarser pixel: the curve, the lookup and the estimates are redone at that size
        p = size.pixel_size
    else:  # pragma: no cover - each round coarsens the pixel; the estimates settle at once
        raise PirqaInputError("no image size holds this structure's guide; set --pixel-size "
                              "and --height-px", source="--pixel-size")
    rows = turn_rows_for_heights(guide2, pixel_size=p, height_px=size.height_px, shape=shape)
    start_u = np.concatenate([np.full(est.curve.width, est.faces[0] + shape.radius),
                              np.full(est.curve.width, est.faces[1] + shape.radius)])
    return Camera(lookup=est.lookup, curve=est.curve, ground=est.ground, guide=guide2,
                  turn_rows=rows, start_u=start_u, shape=shape, pixel_size=p,
                  height_px=size.height_px, faces=est.faces,
                  sizing="+".join(name for name, value in (("pixel_size", pixel_size),
                                                           ("height_px", height_px))
                                  if value is None) or "given")


@dataclass(frozen=True)
class _Estimates:
    curve: BaseCurve
    lookup: Lookup
    ground: np.ndarray
    faces: tuple[float, float]
    heights: np.ndarray


def _estimate(cloud: PointCloud, footprint: Footprint, *, pixel_size: float, guide,
              corner_radius: float, end_extension: float, units: Units) -> _Estimates:
    """The base curve and lookup at ``pixel_size``; ground, faces and guide heights."""
    curve = base_curve(footprint, cloud.origin[:2], pixel_size=pixel_size,
                       corner_radius=corner_radius, end_extension=end_extension, units=units)
    lookup = build_lookup(curve)
    xyz = np.ascontiguousarray(cloud.xyz, dtype=np.float32)
    col, u, z, bad = _kernels.sample_columns(
        xyz, max(1, -(-len(xyz) // _ESTIMATE_POINTS)), lookup.grid, lookup.x0, lookup.y0,
        lookup.cell, lookup.vertices, lookup.cum, lookup.closed, lookup.table, curve.spacing,
        curve.width)
    if bad:  # before the estimates read them (the projection kernel counts the rest)
        _refuse_nonfinite(_kernels.count_nonfinite(xyz))
    near = col >= 0
    if near.sum() < 10:
        raise FootprintError(outside_message(cloud, footprint))
    col, u, z = col[near], u[near], z[near]
    if footprint.ground_z is not None:
        ground = np.full(curve.width, footprint.ground_z - cloud.origin[2])
    else:
        ground = estimate_ground(col, u, z, curve.width, spacing=curve.spacing,
                                 closed=curve.closed, units=units)
    v = z - ground[col]
    faces = estimate_face_offsets(u, v, units)
    heights = guide_heights(guide, footprint, curve)
    if heights is None or guide is None:
        # without an explicit guide, the footprint's expected height is a floor: where
        # points stand higher (a gable, a tower's crown), the structure is that tall there
        observed = estimate_guide(col, u, v, curve.width, spacing=curve.spacing,
                                  closed=curve.closed, face=max(faces), units=units)
        heights = observed if heights is None else np.maximum(heights, observed)
    return _Estimates(curve=curve, lookup=lookup, ground=ground, faces=faces,
                      heights=np.asarray(heights, dtype=np.float64))


# --------------------------------------------------------------------------- image size

DEFAULT_PIXEL_SIZE = 0.02
MIN_PIXEL_SIZE, MAX_PIXEL_SIZE = 0.002, 0.5
MIN_HEIGHT_PX, MAX_HEIGHT_PX = 32, 4096
# the tallest image chosen unasked at the default pixel size; a taller guide coarsens the
# pixel instead (rows and columns both shrink, so the image stays about this size)
AUTO_MAX_HEIGHT_PX = 1024


@dataclass(frozen=True)
class ImageSize:
    """The pixel size (metres) and rows of an image."""

    pixel_size: float
    height_px: int


def guide_fits(top_m: float, *, pixel_size: float, height_px: int, shape: TurnShape) -> bool:
    """Whether an image ``height_px`` rows high turns over the top at ``top_m`` (the first
    turn's row, as :func:`turn_rows_for_heights` places it, leaves room for the turn)."""
    row = int(np.rint((top_m - 0.5 * pixel_size) / pixel_size))
    return row <= height_px - 1 - shape.turn_rows


def held_height(*, pixel_size: float, height_px: int, shape: TurnShape) -> float:
    """The highest guide, metres, that ``height_px`` rows of ``pixel_size`` hold."""
    return max(0.0, (height_px - shape.turn_rows) * pixel_size)


def _rows_needed(top_m: float, pixel_size: float, shape: TurnShape) -> int:
    """Rows a guide ``top_m`` high takes, the turn over the top and a row or two to spare."""
    return int(np.ceil(top_m / pixel_size)) + shape.turn_rows + 2


def _rows_for(top_m: float, pixel_size: float, shape: TurnShape) -> int:
    """Rows to choose for a guide ``top_m`` high: the standard heights first, then steps of
    64 rows."""
    need = _rows_needed(top_m, pixel_size, shape)
    fit = next((h for h in STANDARD_HEIGHTS if need <= h), None)
    return fit if fit is not None else -(-need // 64) * 64


def size_image(top_m: float, *, pixel_size: float, height_px: int | None,
               pixel_size_given: bool, shape: TurnShape, camera_distance: float,
               top_width: float, units: Units = METRES) -> ImageSize:
    """Choose what is left unset so that a guide ``top_m`` high fits (see the module text).

    ``shape`` is the turn at ``pixel_size``. Returns the size to use; when a coarser pixel
    is needed, ``pixel_size`` differs from the one given and the caller plans again at it.
    Raises :class:`PirqaInputError` naming the limit and the fix when the sizes the user
    set cannot hold the guide. Every length is in the cloud's ``units``; the messages give
    metres, as the user's settings are.
    """
    if not math.isfinite(top_m) or top_m <= 0:
        top_m = 0.0
    max_pixel = MAX_PIXEL_SIZE / units.horizontal

    def up_m(v: float) -> str:  # a height, in metres
        return f"{v * units.vertical:.2f}"

    def px_m(v: float) -> str:  # a pixel size, in metres
        return f"{v * units.horizontal:g}"

    def fix_m(v: float) -> str:  # a pixel size to set: metres, up to the whole millimetre
        return f"{math.ceil(round(v * units.horizontal * 1000, 6)) / 1000:g}"

    if height_px is not None:
        if guide_fits(top_m, pixel_size=pixel_size, height_px=height_px, shape=shape):
            return ImageSize(pixel_size, height_px)
        if pixel_size_given:
            rows = _rows_for(top_m, pixel_size, shape)
            coarser = _pixel_for(top_m, height_px, camera_distance, top_width, max_pixel)
            fixes = [f"--height-px {rows}" if rows <= MAX_HEIGHT_PX else None,
                     f"--pixel-size {fix_m(coarser)}" if coarser <= max_pixel else None]
            named = [f for f in fixes if f]
            held = held_height(pixel_size=pixel_size, height_px=height_px, shape=shape)
            raise PirqaInputError(
                f"the guide reaches {up_m(top_m)} m but {height_px} rows of {px_m(pixel_size)} m "
                f"hold {up_m(held)} m up the face before the turn over the top; use "
                f"{' or '.join(named) or 'a lower guide'}, or leave --pixel-size or "
                f"--height-px out to have it chosen", source="--height-px")
        coarser = _pixel_for(top_m, height_px, camera_distance, top_width, max_pixel)
        if coarser > max_pixel:
            raise PirqaInputError(
                f"the guide reaches {up_m(top_m)} m: {height_px} rows cannot hold it at any "
                f"pixel size up to {MAX_PIXEL_SIZE} m; use a larger --height-px",
                source="--height-px")
        return ImageSize(max(coarser, pixel_size), height_px)
    rows = _rows_for(top_m, pixel_size, shape)
    if rows <= (MAX_HEIGHT_PX if pixel_size_given else AUTO_MAX_HEIGHT_PX):
        return ImageSize(pixel_size, rows)
    if pixel_size_given:
        coarser = _pixel_for(top_m, MAX_HEIGHT_PX, camera_distance, top_width, max_pixel)
        raise PirqaInputError(
            f"the guide reaches {up_m(top_m)} m: at {px_m(pixel_size)} m a pixel that takes "
            f"{rows} rows, more than the {MAX_HEIGHT_PX} an image may have; use a --pixel-size "
            f"of at least {fix_m(coarser)}, or leave it out to have it chosen",
            source="--pixel-size")
    coarser = _pixel_for(top_m, AUTO_MAX_HEIGHT_PX, camera_distance, top_width, max_pixel)
    if coarser > max_pixel:
        raise PirqaInputError(
            f"the guide reaches {up_m(top_m)} m, more than an image of {AUTO_MAX_HEIGHT_PX} "
            f"rows holds at any pixel size up to {MAX_PIXEL_SIZE} m; check the guide "
            "(--guide-height) and the footprint's expected height", source="guide")
    return ImageSize(coarser, AUTO_MAX_HEIGHT_PX)


def _pixel_for(top_m: float, height_px: int, camera_distance: float, top_width: float,
               max_pixel: float = MAX_PIXEL_SIZE) -> float:
    """The finest pixel size (a whole thousandth of the unit) at which ``height_px`` rows hold
    a guide ``top_m`` high: face, quarter arcs and top all shrink in rows as the pixel grows.
    Above ``max_pixel`` (the largest allowed, in the same unit) there is none."""
    # rows ~ top / p + pi * d / p + w / p (+ rounding): a first guess, then millimetre steps
    p = (top_m + math.pi * camera_distance + top_width) / max(height_px - 4, 1)
    p = math.ceil(p * 1000) / 1000
    while p <= max_pixel:
        shape = turn_shape(pixel_size=p, camera_distance=camera_distance, top_width=top_width)
        if _rows_needed(top_m, p, shape) <= height_px and guide_fits(
                top_m, pixel_size=p, height_px=height_px, shape=shape):
            return p
        p = round(p + 0.001, 3)
    return p


def _check_cloud(cloud: PointCloud) -> None:
    """Refuse an empty or oversized cloud. Non-finite coordinates are counted where the
    points are read anyway: in the estimates' sample (``plan_camera``) and in the kernel."""
    if len(cloud) == 0:
        raise PirqaInputError("the cloud has no points", source="cloud")
    if len(cloud) >= _kernels.MAX_POINTS:
        raise PirqaInputError(f"{len(cloud)} points are more than one projection takes "
                              f"({_kernels.MAX_POINTS - 1}); crop the structure or thin the "
                              "cloud first", source="cloud")


def _refuse_nonfinite(bad: int) -> None:
    if bad:
        raise PirqaInputError(f"{bad} points have NaN or infinite coordinates; "
                              "remove them before projecting", source="cloud")


def project_cloud(cloud: PointCloud, footprint: Footprint, *, pixel_size: float | None = None,
                  height_px: int | None = None, guide=None, camera_distance: float = 0.25,
                  corner_radius: float = 0.5, end_extension: float = 1.0,
                  units: Units = METRES, fill_holes: bool = True,
                  reference: bool = False) -> McopImage:
    """Project a structure's points into an MCOP image.

    Parameters
    ----------
    cloud : PointCloud
        The structure's points (crop a site first with ``crop_to_footprint``).
    footprint : Footprint
    pixel_size : float, optional
        Column spacing and turtle step, metres. By default 2 cm, coarser when the guide
        is too tall for :data:`AUTO_MAX_HEIGHT_PX` rows (or for ``height_px``, if given).
    height_px : int, optional
        Image height. By default 256 or 384, whichever holds the guide and the turn over
        the top, or more rows (in steps of 64) for a taller guide. When both are given and
        cannot hold the guide, :class:`PirqaInputError` says so: the image never cuts the
        structure short. ``meta["image_size"]`` records the size and what was chosen.
    guide : float or sequence of float, optional
        Expected height above ground: one number or heights along the footprint, used as
        given. Without it, the footprint's ``expected_height_m`` is used where the points
        stand lower and the highest points (smoothed) where they stand higher; without
        either, the guide is estimated from the highest points.
    camera_distance : float
        Distance of the slit camera from the faces, metres.
    corner_radius, end_extension : float
        The arcs that round the footprint's corners; how far an open footprint is imaged
        past each end.
    units : Units
        The cloud's units. Every length above is in them (metres for a cloud in metres;
        :func:`pirqa.mcop.units.cloud_frame` converts metre settings for a cloud in feet);
        the image is in them too, ``meta["image_size"]`` names them (``length_unit``) and
        gives the guide's top in metres (``guide_max_m``), and messages speak metres.
    fill_holes : bool
        Fill single-pixel sampling gaps from their neighbours (see
        :func:`assemble`); the count is kept in ``meta["pixels_gap_filled"]``.
    reference : bool
        Use the slow NumPy reference instead of the kernel (for tests).

    Returns
    -------
    McopImage
        Height ``height_px``, width twice the base curve's columns (path a, then path b).
    """
    _check_cloud(cloud)
    cam = plan_camera(cloud, footprint, pixel_size=pixel_size, height_px=height_px,
                      guide=guide, camera_distance=camera_distance, corner_radius=corner_radius,
                      end_extension=end_extension, units=units)
    run = project_reference if reference else project_kernel
    depth, index = run(cloud.xyz, cam)
    return assemble(cloud, footprint, cam, depth, index, fill_holes=fill_holes, units=units)


def project_kernel(xyz: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Depth and point index of each pixel (``_kernels.project_points``); refuses points
    with NaN or infinite coordinates."""
    lk, sh = cam.lookup, cam.shape
    depth, index, bad = _kernels.project_points(
        np.ascontiguousarray(xyz, dtype=np.float32), lk.grid, lk.x0, lk.y0, lk.cell,
        lk.vertices, lk.cum, lk.closed, lk.table, cam.curve.spacing, cam.curve.width,
        np.ascontiguousarray(cam.ground, dtype=np.float64),
        _kernels.column_table(cam.turn_rows, cam.start_u, cam.pixel_size, sh.radius,
                              sh.top_rows), cam.pixel_size, sh.radius,
        sh.arc_rows, sh.top_rows, sh.step, cam.height_px, max(1, numba.get_num_threads()))
    _refuse_nonfinite(int(bad))
    return depth, index


def assemble(cloud: PointCloud, footprint: Footprint, cam: Camera, depth: np.ndarray,
             index: np.ndarray, *, fill_holes: bool = True,
             min_neighbours: int = 5, units: Units = METRES) -> McopImage:
    """Turn the kernel's depth and index buffers (left as they are) into an
    :class:`McopImage`.

    With ``fill_holes``, empty pixels that are sampling gaps rather than missing surface are
    filled: a scan about as dense as the pixel grid leaves a fifth or more of the pixels of
    an intact face empty, because points and pixels do not line up. An empty pixel with at
    least ``min_neighbours`` observed pixels among its 8 neighbours, within its camera path
    (the paths' neighbouring columns are far apart in space), takes the nearest of them (its
    depth and its point). Larger holes (erosion, gaps in the scan) stay empty.
    """
    height, width2 = depth.shape
    w = cam.curve.width
    channels = np.empty((5, height, width2), dtype=np.float32)
    mask = np.empty((height, width2), dtype=bool)
    has_shadow = "shadow" in cloud.extra
    shadow = np.empty((height, width2) if has_shadow else (1, 1), dtype=bool)
    colors = cloud.colors if cloud.colors is not None else np.zeros((1, 3), np.float32)
    flags = np.asarray(cloud.extra["shadow"], dtype=bool) if has_shadow else np.zeros(1, bool)
    filled = int(_kernels.compose_pixels(
        depth, index, _kernels.compose_tiles(np.array([0, w, 2 * w])), fill_holes,
        min_neighbours, colors, cloud.colors is not None, flags, has_shadow, channels, mask,
        shadow))
    rotation_channel(cam.turn_rows, height_px=height, shape=cam.shape, out=channels[4])
    shadow_channel = shadow if has_shadow else None
    centers = np.concatenate([cam.curve.centers, cam.curve.centers[::-1]])
    normals = np.concatenate([cam.curve.normals, -cam.curve.normals[::-1]])
    ground = np.concatenate([cam.ground, cam.ground[::-1]])
    names = ("outer", "inner") if cam.curve.closed else ("left", "right")
    paths = (PathLayout(names[0], 0, w, cam.curve.closed),
             PathLayout(names[1], w, w, cam.curve.closed))
    return McopImage(
        channels=channels, mask=mask, pixel_size=cam.pixel_size,
        column_spacing=cam.curve.spacing, centers=centers, normals=normals,
        ground=ground.astype(np.float64), guide=cam.guide.astype(np.float64),
        start_u=cam.start_u.astype(np.float64), turn=cam.shape, paths=paths,
        origin=cloud.origin.copy(), crs=cloud.crs, footprint=footprint.geojson,
        shadow=shadow_channel,
        meta={"points_in": int(len(cloud)), "pixels_observed": int(mask.sum()),
              "pixels_gap_filled": filled, "end_extension_m": cam.curve.extension,
              "face_offsets_m": list(cam.faces),
              "image_size": {"pixel_size": cam.pixel_size, "height_px": height,
                             "chosen": cam.sizing, "length_unit": units.name,
                             "guide_max_m": float(cam.guide.max()) * units.vertical}},
    )


# --------------------------------------------------------------------------- reference


def _row_depth_reference(u, v, j0, start_u, p, shape: TurnShape):
    """Vectorised twin of ``_kernels._row_depth``: (row, depth) per point, row -1 if none."""
    k, top, radius, step = shape.arc_rows, shape.top_rows, shape.radius, shape.step
    vc = p * (j0 + 0.5)
    c1 = start_u - radius
    c2 = c1 - top * p
    row = np.full(len(u), -1, dtype=np.int64)
    depth = np.zeros(len(u))
    band = (v < vc) & (u > c2 + 2 * p) & (u < c1 - 2 * p) & (v >= vc - min(radius, 0.1))
    below = (v < vc) & ~band
    near_side = below & (u >= 0.5 * (c1 + c2))
    up = near_side & (v >= 0)
    row[up] = (v[up] / p).astype(np.int64)
    depth[up] = (start_u - u)[up]
    down = below & ~near_side
    m = np.floor((vc - v) / p + 0.5).astype(np.int64)
    row[down] = (j0 + 2 * k + top + m)[down]
    depth[down] = (u - (c2 - radius))[down]
    above = v >= vc
    arc1 = above & (u >= c1)
    ang = np.arctan2(v - vc, u - c1)
    row[arc1] = (j0 + np.floor(ang / step + 0.5).astype(np.int64))[arc1]
    depth[arc1] = (radius - np.hypot(u - c1, v - vc))[arc1]
    across = (above & ~arc1 & (u > c2)) | band
    t = np.floor((c1 - u) / p + 0.5).astype(np.int64)
    row[across] = (j0 + k + t)[across]
    depth[across] = (vc + radius - v)[across]
    arc2 = above & ~arc1 & ~across & ~band
    ang = np.arctan2(c2 - u, v - vc)
    row[arc2] = (j0 + k + top + np.floor(ang / step + 0.5).astype(np.int64))[arc2]
    depth[arc2] = (radius - np.hypot(c2 - u, v - vc))[arc2]
    return row, depth


def project_reference(xyz: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Slow, obvious projection: brute-force nearest segment, vectorised rows, sort z-buffer."""
    xyz = np.asarray(xyz, dtype=np.float32).astype(np.float64)
    _refuse_nonfinite(_kernels.count_nonfinite(xyz))
    verts = cam.lookup.vertices
    a, b = verts[:-1], verts[1:]
    seg = b - a
    l2 = np.maximum((seg ** 2).sum(axis=1), 1e-300)
    n = len(xyz)
    s = np.full(n, -1.0)
    u = np.zeros(n)
    for lo in range(0, n, 2000):
        q = xyz[lo:lo + 2000, None, :2] - a[None]
        t = np.clip((q * seg[None]).sum(-1) / l2[None], 0, 1)
        d = q - t[..., None] * seg[None]
        d2 = (d ** 2).sum(-1)
        k = d2.argmin(axis=1)
        rows = np.arange(len(k))
        dist = np.sqrt(d2[rows, k])
        cross = seg[k, 0] * q[rows, k, 1] - seg[k, 1] * q[rows, k, 0]
        cum = cam.lookup.cum
        s[lo:lo + 2000] = cum[k] + t[rows, k] * (cum[k + 1] - cum[k])
        u[lo:lo + 2000] = np.where(cross < 0, -dist, dist)
    if cam.curve.closed:
        s = np.where(s >= cam.lookup.cum[-1], s - cam.lookup.cum[-1], s)
    # the kernel only sees points inside its lookup grid's reach
    lk = cam.lookup
    cx = np.floor((xyz[:, 0] - lk.x0) / lk.cell).astype(np.int64)
    cy = np.floor((xyz[:, 1] - lk.y0) / lk.cell).astype(np.int64)
    ny, nx = lk.grid.shape
    inside = (cx >= 0) & (cy >= 0) & (cx < nx) & (cy < ny)
    inside[inside] = lk.grid[cy[inside], cx[inside]] >= 0
    w = cam.curve.width
    c = np.minimum((s / cam.curve.spacing).astype(np.int64), w - 1)
    v = xyz[:, 2] - cam.ground[c]
    depth = np.full((cam.height_px, 2 * w), np.inf, dtype=np.float32)
    index = np.full((cam.height_px, 2 * w), -1, dtype=np.int64)
    pixs: list[np.ndarray] = []
    deps: list[np.ndarray] = []
    idxs: list[np.ndarray] = []
    for side in (0, 1):
        col = c if side == 0 else 2 * w - 1 - c
        us = u if side == 0 else -u
        row, d = _row_depth_reference(us, v, cam.turn_rows[col], cam.start_u[col],
                                      cam.pixel_size, cam.shape)
        ok = inside & (row >= 0) & (row < cam.height_px) & (d > 0)
        pixs.append(row[ok] * 2 * w + col[ok])
        deps.append(d[ok].astype(np.float32))
        idxs.append(np.nonzero(ok)[0])
    pix, dep, idx = np.concatenate(pixs), np.concatenate(deps), np.concatenate(idxs)
    order = np.lexsort((idx, dep, pix))
    pix, dep, idx = pix[order], dep[order], idx[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    depth.ravel()[pix[first]] = dep[first]
    index.ravel()[pix[first]] = idx[first]
    return depth, index


def heights_from_sequence(values: Sequence[float] | float | None):
    """Parse a CLI guide: None, one number, or comma-separated heights."""
    if values is None:
        return None
    if isinstance(values, int | float):
        return float(values)
    return [float(x) for x in values]
