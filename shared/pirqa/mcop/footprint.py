"""Footprints: the archaeologist's rough outline of a structure, and the camera paths along it.

A footprint is a GeoJSON FeatureCollection with exactly one Feature whose geometry is a
``LineString`` (a free-standing wall, drawn along its centre line) or a ``Polygon`` (a closed
building or tower, its ring drawn along the walls). Coordinates are (x, y) in the cloud's CRS.
Feature properties may hold ``expected_height_m`` and ``ground_z`` (numbers).

Every footprint yields two camera paths over one *base curve*: the footprint with its corners
rounded (so that columns never fold over at a corner) and, for an open line, extended past
both ends. Path ``a`` walks the base curve forwards looking at its left side, path ``b`` walks
it backwards looking at the other side; for a Polygon the ring is oriented so that ``a`` is the
outer path and ``b`` the inner one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pirqa.errors import FootprintError

# |x|, |y| beyond this is no map coordinate (Web Mercator stops at 2e7 m); refusing it keeps
# shapely's buffer and the rasters finite
MAX_COORDINATE = 1e8
# columns per camera path: 4 km of wall at 2 cm, twenty times the paper's largest image; a
# longer footprint would allocate gigabytes, so it is refused with what to do instead
MAX_COLUMNS = 200_000
# the crop raster coarsens its cells to stay under this many cells
MAX_CROP_CELLS = 16_000_000

@dataclass(frozen=True)
class Footprint:
    """A parsed, validated footprint.

    Attributes
    ----------
    coords : (K, 2) float64
        Vertices in the cloud's CRS. For a Polygon the ring is not repeated at the end.
    closed : bool
        True for a Polygon (building, tower), False for a LineString (wall).
    expected_height_m : float or None
    ground_z : float or None
    geojson : dict
        The FeatureCollection as given, kept so an MCOP file can carry it.
    """

    coords: np.ndarray
    closed: bool
    expected_height_m: float | None = None
    ground_z: float | None = None
    geojson: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def kind(self) -> str:
        return "polygon" if self.closed else "linestring"


# a footprint is drawn roughly by a person: thousands of vertices at most (10^6 made the
# structures list weigh 10.6 MB)
MAX_VERTICES = 20_000


def _number(value, name: str, *, positive: bool = False) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FootprintError(f"property {name!r} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise FootprintError(f"property {name!r} must be positive, got {value!r}")
    return float(value)


def _coords(raw, what: str) -> np.ndarray:
    if not isinstance(raw, list | tuple | np.ndarray):
        raise FootprintError(f"{what} coordinates must be a list of [x, y] numbers")
    if len(raw) > MAX_VERTICES:
        raise FootprintError(f"{what} has {len(raw):,} vertices, more than {MAX_VERTICES:,}; "
                             "a footprint is drawn roughly: simplify it (QGIS: Simplify)")
    for position in raw:
        # NumPy would read "1.5" and true as numbers: a footprint's coordinates are numbers
        if not isinstance(position, list | tuple | np.ndarray) or not all(
                isinstance(c, numbers.Real) and not isinstance(c, bool | np.bool_)
                for c in position):
            raise FootprintError(f"{what} coordinates must be [x, y] numbers, got "
                                 f"{str(position)[:60]}")
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise FootprintError(f"{what} coordinates must be a list of [x, y] numbers") from None
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise FootprintError(f"{what} coordinates must be a list of [x, y] positions, "
                             f"got an array of shape {arr.shape}")
    arr = arr[:, :2]
    if not np.all(np.isfinite(arr)):
        raise FootprintError(f"{what} coordinates contain NaN or infinite values")
    if np.abs(arr).max() > MAX_COORDINATE:
        raise FootprintError(f"{what} coordinates must lie within ±{MAX_COORDINATE:.0e} of 0, "
                             f"got {np.abs(arr).max():.3g}; use the cloud's projected CRS")
    # drop consecutive duplicates
    keep = np.ones(len(arr), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(arr, axis=0)) > 1e-9, axis=1)
    return arr[keep]


def parse_footprint(obj, *, source: str | None = None) -> Footprint:
    """Validate a GeoJSON object (dict) and return a :class:`Footprint`.

    Raises
    ------
    FootprintError
        Malformed GeoJSON, not exactly one Feature, an unsupported geometry, too few
        vertices, a degenerate (zero length or area) or self-intersecting outline.
    """
    try:
        return _parse(obj)
    except FootprintError as exc:
        if source and exc.source is None:
            raise FootprintError(exc.message, source=source) from None
        raise


def _parse(obj) -> Footprint:
    if not isinstance(obj, dict):
        raise FootprintError("a footprint must be a GeoJSON FeatureCollection object")
    if obj.get("type") == "Feature":
        obj = {"type": "FeatureCollection", "features": [obj]}
    if obj.get("type") != "FeatureCollection" or not isinstance(obj.get("features"), list):
        raise FootprintError("a footprint must be a GeoJSON FeatureCollection with one Feature, "
                             f"got type {obj.get('type')!r}")
    features = obj["features"]
    if len(features) != 1:
        raise FootprintError(f"the FeatureCollection must hold exactly one Feature (one "
                             f"structure), it holds {len(features)}")
    feature = features[0]
    if not isinstance(feature, dict) or not isinstance(feature.get("geometry"), dict):
        raise FootprintError("the Feature has no geometry object")
    geometry = feature["geometry"]
    props = feature.get("properties") or {}
    if not isinstance(props, dict):
        raise FootprintError("the Feature's properties must be an object")
    height = _number(props.get("expected_height_m"), "expected_height_m", positive=True)
    ground = _number(props.get("ground_z"), "ground_z")
    gtype = geometry.get("type")
    raw = geometry.get("coordinates")
    if gtype == "MultiPolygon":  # QGIS's default polygon layer: one part is one Polygon
        if not isinstance(raw, list) or len(raw) != 1:
            n = len(raw) if isinstance(raw, list) else 0
            raise FootprintError(f"a MultiPolygon footprint must have exactly one part (one "
                                 f"building), it has {n}; split it into one structure per part")
        gtype, raw = "Polygon", raw[0]
    if gtype == "LineString":
        coords = _coords(raw, "LineString")
        if len(coords) < 2:
            raise FootprintError("a LineString footprint needs at least two distinct points")
        closed = False
    elif gtype == "Polygon":
        if not isinstance(raw, list) or not raw:
            raise FootprintError("a Polygon footprint needs an exterior ring")
        if len(raw) > 1:
            raise FootprintError("Polygon footprints with holes are not supported: draw the "
                                 "building's wall ring only")
        coords = _coords(raw[0], "Polygon ring")
        if len(coords) > 1 and np.allclose(coords[0], coords[-1]):
            coords = coords[:-1]
        if len(coords) < 3:
            raise FootprintError("a Polygon footprint needs at least three distinct vertices")
        closed = True
    else:
        raise FootprintError(f"unsupported footprint geometry {gtype!r}: use LineString for a "
                             "free-standing wall or Polygon (or a one-part MultiPolygon) for a "
                             "closed building")
    _check_shape(coords, closed)
    return Footprint(coords=coords, closed=closed, expected_height_m=height, ground_z=ground,
                     geojson=json.loads(json.dumps(obj)))


def _check_shape(coords: np.ndarray, closed: bool) -> None:
    import shapely

    if closed:
        geom = shapely.Polygon(coords)
        centred = coords - coords.mean(axis=0)
        if np.linalg.svd(centred, compute_uv=False)[-1] < 1e-6 * max(1.0, len(coords)):
            raise FootprintError("the Polygon footprint is degenerate (zero area): its vertices "
                                 "lie on a line")
        if not geom.is_valid:
            raise FootprintError("the Polygon footprint intersects itself; redraw the ring so "
                                 "that its edges do not cross")
    else:
        geom = shapely.LineString(coords)
        if geom.length < 0.1:
            raise FootprintError(f"the LineString footprint is degenerate: it is only "
                                 f"{geom.length:.3f} m long")
        if not geom.is_simple:
            raise FootprintError("the LineString footprint crosses itself; draw a wall as a "
                                 "line that does not self-intersect")


def load_footprint(path: str | Path) -> Footprint:
    """Read and validate a GeoJSON footprint file."""
    path = Path(path)
    return parse_footprint(_read_json(path), source=str(path))


def _read_json(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FootprintError("file not found", source=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FootprintError(f"cannot read the file ({exc})", source=str(path)) from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FootprintError(f"not valid JSON (line {exc.lineno}: {exc.msg})",
                             source=str(path)) from None
    return obj


def safe_name(name: str) -> str:
    """A structure's name as a folder name: letters, digits, ``-``, ``_`` and ``.``; runs of
    anything else (spaces, slashes) become one ``_`` ("house 1" -> "house_1")."""
    out = re.sub(r"[^A-Za-z0-9._-]+", "_", name.strip()).strip("._")
    return out[:100]


def load_footprints(path: str | Path, crs: str | None = None) -> list[tuple[str, Footprint]]:
    """Read a GeoJSON file of one or many structures: ``[(folder name, Footprint), ...]``.

    One Feature may go unnamed (its name is then the file's stem); with several, each needs
    a ``name`` property, and no two may share a folder name. A file that declares its CRS
    (``crs`` member) is reprojected to ``crs``, the cloud's (:func:`in_crs`; refused when
    the cloud has none), before it is checked.
    """
    path = Path(path)
    return [(folder, footprint) for _, folder, footprint in
            split_footprints(_read_json(path), crs, source=str(path), default_name=path.stem)]


def split_footprints(obj, crs: str | None = None, *, source: str | None = None,
                     default_name: str | None = None) -> list[tuple[str, str, Footprint]]:
    """The structures of a GeoJSON object of one or many: ``[(name, folder, Footprint)]``.

    What :func:`load_footprints` reads from a file, and the API from a request: with one
    Feature, ``default_name`` stands in for a missing ``name`` property (None: it needs
    one); with several, each needs a ``name``, and no two may share a folder name.
    """
    features = obj.get("features") if isinstance(obj, dict) else None
    if not isinstance(features, list) or len(features) <= 1:
        if isinstance(obj, dict):
            obj = in_crs(obj, crs, source=source)
        footprint = parse_footprint(obj, source=source)
        props = footprint.geojson["features"][0].get("properties", {}) or {}
        name = str(props["name"]) if props.get("name") else default_name
        if not name:
            raise FootprintError("the feature has no 'name' property; name each structure",
                                 source=source)
        return [(name, safe_name(name) or "structure", footprint)]
    out: list[tuple[str, str, Footprint]] = []
    seen: dict[str, str] = {}
    for i, feature in enumerate(features):
        props = (feature.get("properties") or {}) if isinstance(feature, dict) else {}
        name = props.get("name") if isinstance(props, dict) else None
        if not isinstance(name, str) or not safe_name(name):
            raise FootprintError(f"feature {i + 1} of {len(features)} has no 'name' property; "
                                 f"a file of several structures names each one",
                                 source=source)
        folder = safe_name(name)
        if folder in seen:
            raise FootprintError(f"two structures are named {seen[folder]!r} and {name!r}, "
                                 f"which share the folder {folder!r}; give each its own name",
                                 source=source)
        seen[folder] = name
        one = {"type": "FeatureCollection", "features": [feature]}
        if "crs" in obj:
            one["crs"] = obj["crs"]
        try:
            footprint = _parse(in_crs(one, crs))
        except FootprintError as exc:
            raise FootprintError(f"structure {name!r}: {exc.message}", source=source) from None
        out.append((name, folder, footprint))
    return out


def footprint_bounds(footprint: Footprint, buffer_m: float = 1.5
                     ) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) of the footprint grown by ``buffer_m``, in its CRS."""
    lo = footprint.coords.min(axis=0) - buffer_m
    hi = footprint.coords.max(axis=0) + buffer_m
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


# --------------------------------------------------------------------------- base curve


def _round_corners(pts: np.ndarray, closed: bool, radius: float, step: float) -> np.ndarray:
    """Replace each corner of a polyline by a circular arc of ``radius`` (or less where the
    adjacent edges are short), sampled every ``step`` metres or finer."""
    n = len(pts)
    out: list[np.ndarray] = []
    if not closed:
        out.append(pts[0])
    vertices = range(n) if closed else range(1, n - 1)
    for k in vertices:
        prev, cur, nxt = pts[k - 1], pts[k], pts[(k + 1) % n]
        e1, e2 = cur - prev, nxt - cur
        l1, l2 = float(np.hypot(*e1)), float(np.hypot(*e2))
        d1, d2 = e1 / l1, e2 / l2
        turn = math.atan2(d1[0] * d2[1] - d1[1] * d2[0], float(d1 @ d2))
        if abs(turn) < 1e-3 or radius <= 0:
            out.append(cur)
            continue
        half = math.tan(abs(turn) / 2)
        trim = min(radius * half, 0.5 * l1, 0.5 * l2)
        r = trim / half
        start = cur - d1 * trim
        left = np.array([-d1[1], d1[0]])
        center = start + np.sign(turn) * r * left
        a0 = math.atan2(*(start - center)[::-1])
        n_arc = max(2, int(math.ceil(abs(turn) * r / (step / 4))) + 1)
        angles = a0 + np.linspace(0.0, turn, n_arc)
        out.extend(center + r * np.stack([np.cos(angles), np.sin(angles)], axis=1))
    if not closed:
        out.append(pts[-1])
    return np.asarray(out)


@dataclass(frozen=True)
class BaseCurve:
    """The base curve resampled at column boundaries.

    Attributes
    ----------
    vertices : (W + 1, 2) float64
        Points at arc length ``k * spacing``, k = 0..W (closed: the last equals the first).
    centers : (W, 2) float64
        Column centres, at arc length ``(i + 0.5) * spacing``.
    normals : (W, 2) float64
        Unit left normals at the column centres (path ``a`` looks along ``-normals``).
    spacing : float
        Column spacing along the curve, within a fraction of a percent of the pixel size.
    closed : bool
    """

    vertices: np.ndarray
    centers: np.ndarray
    normals: np.ndarray
    spacing: float
    closed: bool
    reversed: bool = False
    extension: float = 0.0

    @property
    def width(self) -> int:
        return len(self.centers)

    @property
    def length(self) -> float:
        return self.spacing * self.width


def _interp_curve(poly: np.ndarray, cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=1)


def base_curve(footprint: Footprint, origin_xy: np.ndarray, *, pixel_size: float,
               corner_radius: float = 0.5, end_extension: float = 1.0,
               units: Any = None) -> BaseCurve:
    """Build the rounded, resampled base curve of a footprint in local coordinates.

    Parameters
    ----------
    footprint : Footprint
    origin_xy : (2,) float64
        The cloud's local origin (x, y); the curve is returned relative to it.
    pixel_size : float
        Column spacing target in metres.
    corner_radius : float
        Radius of the arcs that replace corners.
    end_extension : float
        How far an open line is extended past each end, so that wall ends are imaged.
    units : pirqa.mcop.units.Units, optional
        The cloud's units, which every length here is in (messages speak metres); None:
        metres. (Not imported here: the units module reads footprints.)
    """
    pts = np.asarray(footprint.coords, dtype=np.float64) - np.asarray(origin_xy)[:2]
    closed = footprint.closed
    flipped = False
    if closed:
        # orient the ring clockwise, so that the left normal points outwards (path a = outer)
        x, y = pts[:, 0], pts[:, 1]
        signed_area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
        if signed_area > 0:
            pts = pts[::-1].copy()
            flipped = True
    else:
        d0 = pts[1] - pts[0]
        d1 = pts[-1] - pts[-2]
        pts = pts.copy()
        pts[0] = pts[0] - d0 / np.hypot(*d0) * end_extension
        pts[-1] = pts[-1] + d1 / np.hypot(*d1) * end_extension
    poly = _round_corners(pts, closed, corner_radius, pixel_size)
    if closed:
        poly = np.vstack([poly, poly[:1]])
    seg = np.hypot(*np.diff(poly, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-12])
    poly = poly[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    length = float(cum[-1])
    columns = round(length / pixel_size) if closed else math.ceil(length / pixel_size)
    width = max(1, int(columns))
    if width > MAX_COLUMNS:
        metres = units.horizontal if units is not None else 1.0
        raise FootprintError(f"the footprint is {length * metres:,.0f} m long: at a "
                             f"pixel size of {pixel_size * metres:.4g} m its image "
                             f"would have {width:,} columns, more than "
                             f"{MAX_COLUMNS:,}; split the structure into parts or use a larger "
                             "pixel size")
    spacing = length / width
    vertices = _interp_curve(poly, cum, np.arange(width + 1) * spacing)
    if closed:
        vertices[-1] = vertices[0]
    centers = _interp_curve(poly, cum, (np.arange(width) + 0.5) * spacing)
    # tangent from points half a column either side (wrapping for a ring)
    s_lo = (np.arange(width) + 0.25) * spacing
    s_hi = (np.arange(width) + 0.75) * spacing
    tangent = _interp_curve(poly, cum, s_hi) - _interp_curve(poly, cum, s_lo)
    tangent /= np.maximum(np.hypot(*tangent.T), 1e-12)[:, None]
    normals = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return BaseCurve(vertices=vertices, centers=centers, normals=normals, spacing=spacing,
                     closed=closed, reversed=flipped, extension=0.0 if closed else end_extension)


def footprint_geometry(footprint: Footprint):
    """Return the footprint as a shapely geometry (in the CRS)."""
    import shapely

    if footprint.closed:
        return shapely.Polygon(footprint.coords)
    return shapely.LineString(footprint.coords)


@dataclass(frozen=True)
class CropRaster:
    """The buffer zone of a footprint rasterised around the points: ``grid[iy, ix]`` says
    whether the cell ``[x0 + ix * cell, x0 + (ix + 1) * cell) x [y0 + iy * cell, ...)``
    (local coordinates) lies in the zone."""

    grid: np.ndarray  # (ny, nx) bool
    x0: float
    y0: float
    cell: float


def crop_raster(lo_xy, hi_xy, footprint: Footprint, *, buffer_m: float = 1.5,
                origin_xy: np.ndarray | None = None, cell: float = 0.05) -> CropRaster | None:
    """Rasterise the zone within ``buffer_m`` of the footprint over the points' bounds.

    ``lo_xy``/``hi_xy``: the (2,) local bounds of the points (None: the whole zone).
    Returns None when the zone and the bounds do not meet.
    """
    import shapely

    origin_xy = np.zeros(2) if origin_xy is None else np.asarray(origin_xy, dtype=np.float64)[:2]
    zone = footprint_geometry(footprint).buffer(buffer_m)
    x0, y0, x1, y1 = zone.bounds
    x0 -= origin_xy[0]
    x1 -= origin_xy[0]
    y0 -= origin_xy[1]
    y1 -= origin_xy[1]
    if lo_xy is not None:
        # only the part of the zone where points are needs a raster
        x0, y0 = max(x0, float(lo_xy[0]) - cell), max(y0, float(lo_xy[1]) - cell)
        x1, y1 = min(x1, float(hi_xy[0]) + cell), min(y1, float(hi_xy[1]) + cell)
    if not (x0 < x1 and y0 < y1):
        return None
    while math.ceil((x1 - x0) / cell) * math.ceil((y1 - y0) / cell) > MAX_CROP_CELLS:
        cell *= 2
    nx = max(1, int(math.ceil((x1 - x0) / cell)))
    ny = max(1, int(math.ceil((y1 - y0) / cell)))
    gx = x0 + (np.arange(nx) + 0.5) * cell + origin_xy[0]
    gy = y0 + (np.arange(ny) + 0.5) * cell + origin_xy[1]
    shapely.prepare(zone)
    grid = shapely.contains_xy(zone, *np.meshgrid(gx, gy))  # (ny, nx)
    return CropRaster(grid=np.ascontiguousarray(grid), x0=x0, y0=y0, cell=cell)


def crop_mask(xyz: np.ndarray, footprint: Footprint, *, buffer_m: float = 1.5,
              origin_xy: np.ndarray | None = None, cell: float = 0.05) -> np.ndarray:
    """Return a boolean mask of the points within ``buffer_m`` of the footprint.

    A Polygon footprint keeps its interior too. The test is made on a raster of
    ``cell``-sized squares (exact for cells wholly inside or outside the buffer zone; the
    boundary is resolved to one cell), so it stays fast on tens of millions of points: one
    compiled pass for the bounds and one for the lookup, with no temporary arrays.

    Parameters
    ----------
    xyz : (N, 2) or (N, 3) float array, local coordinates (add ``origin_xy`` to reach the CRS)
    """
    from pirqa.mcop import _kernels  # Numba loads only when a cloud is cropped

    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] not in (2, 3):
        raise FootprintError(f"points must be an (N, 2) or (N, 3) array, got {xyz.shape}")
    lo = hi = None
    if len(xyz):
        lo, hi = _kernels.xy_bounds(xyz)
    raster = crop_raster(lo, hi, footprint, buffer_m=buffer_m, origin_xy=origin_xy, cell=cell)
    if raster is None:
        return np.zeros(len(xyz), dtype=bool)
    out = np.empty(len(xyz), dtype=bool)
    _kernels.raster_lookup(xyz, raster.grid, raster.x0, raster.y0, raster.cell, out)
    return out


def crop_mask_reference(xy: np.ndarray, footprint: Footprint, *, buffer_m: float = 1.5,
                        origin_xy: np.ndarray | None = None, cell: float = 0.05) -> np.ndarray:
    """:func:`crop_mask` in NumPy: the reference the kernel is tested against."""
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    lo = hi = None
    if len(xy):
        lo, hi = xy.min(axis=0), xy.max(axis=0)
    raster = crop_raster(lo, hi, footprint, buffer_m=buffer_m, origin_xy=origin_xy, cell=cell)
    if raster is None:
        return np.zeros(len(xy), dtype=bool)
    ny, nx = raster.grid.shape
    ix = np.floor((xy[:, 0] - raster.x0) / raster.cell).astype(np.int64)
    iy = np.floor((xy[:, 1] - raster.y0) / raster.cell).astype(np.int64)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    out = np.zeros(len(xy), dtype=bool)
    out[inside] = raster.grid[iy[inside], ix[inside]]
    return out


def crop_to_footprint(cloud, footprint: Footprint, *, buffer_m: float = 1.5):
    """Cut a structure out of a larger site cloud: its points within ``buffer_m`` of the
    footprint (and inside a Polygon). Raises FootprintError if none are there."""
    keep = crop_mask(cloud.xyz, footprint, buffer_m=buffer_m, origin_xy=cloud.origin[:2])
    if not keep.any():
        raise FootprintError(outside_message(cloud, footprint))
    if keep.all():  # a structure's own cloud: nothing to cut, so nothing is copied
        return dataclasses.replace(cloud, extra=dict(cloud.extra))
    return cloud.subset(keep)


def outside_message(cloud, footprint: Footprint) -> str:
    lo = cloud.xyz[:, :2].min(axis=0) + cloud.origin[:2] if len(cloud) else np.zeros(2)
    hi = cloud.xyz[:, :2].max(axis=0) + cloud.origin[:2] if len(cloud) else np.zeros(2)
    flo, fhi = footprint.coords.min(axis=0), footprint.coords.max(axis=0)
    return (f"the footprint lies outside the cloud: the cloud spans x {lo[0]:.2f}..{hi[0]:.2f}, "
            f"y {lo[1]:.2f}..{hi[1]:.2f} but the footprint spans x {flo[0]:.2f}..{fhi[0]:.2f}, "
            f"y {flo[1]:.2f}..{fhi[1]:.2f}; check that both use the same CRS")


OUTSIDE_MARGIN = 0.05  # of the cloud's longer side: the web app's editor uses the same


def check_within(footprint: Footprint, cloud_bounds, *, margin: float = OUTSIDE_MARGIN,
                 what: str = "the cloud") -> None:
    """Refuse a footprint with a vertex beyond ``cloud_bounds`` (x0, y0, x1, y1) grown by
    ``margin`` of the cloud's longer side: drawn off the survey, or in another CRS.

    Raises :class:`FootprintError` naming how many vertices are out and both extents.
    """
    x0, y0, x1, y1 = (float(v) for v in cloud_bounds)
    pad = margin * max(x1 - x0, y1 - y0)
    c = footprint.coords
    out = (c[:, 0] < x0 - pad) | (c[:, 0] > x1 + pad) | (c[:, 1] < y0 - pad) | (c[:, 1] > y1 + pad)
    if not out.any():
        return
    flo, fhi = c.min(axis=0), c.max(axis=0)
    raise FootprintError(
        f"the footprint lies outside {what}: {int(out.sum())} of its {len(c)} vertices are "
        f"beyond its extent (x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f}); the footprint "
        f"spans x {flo[0]:.2f}..{fhi[0]:.2f}, y {flo[1]:.2f}..{fhi[1]:.2f}. Draw it on the "
        f"structure, or check that the footprint and the survey use the same CRS",
        source="footprint")


def declared_crs(obj: Any) -> str | None:
    """The CRS a GeoJSON footprint declares in its (GeoJSON 2008) ``crs`` member, or None.

    ``{"crs": {"type": "name", "properties": {"name": "EPSG:2154"}}}``, as QGIS writes it, on
    the FeatureCollection or its Feature; an OGC URN is turned into ``EPSG:<code>``.
    """
    if not isinstance(obj, dict):
        return None
    holders = [obj] + [f for f in obj.get("features") or [] if isinstance(f, dict)]
    for holder in holders:
        crs = holder.get("crs")
        if crs is None:
            continue
        name = (crs.get("properties") or {}).get("name") if isinstance(crs, dict) else None
        if not isinstance(name, str) or not name.strip():
            raise FootprintError("the footprint's crs member must be {\"type\": \"name\", "
                                 "\"properties\": {\"name\": \"EPSG:<code>\"}}")
        urn = re.fullmatch(r"urn:ogc:def:crs:EPSG:[^:]*:(\d+)", name.strip(), re.IGNORECASE)
        return f"EPSG:{urn.group(1)}" if urn else name.strip()
    return None


def in_crs(obj: dict[str, Any], target: str | None, *, source: str | None = None
           ) -> dict[str, Any]:
    """The footprint GeoJSON in the coordinates of ``target`` (the site's or cloud's CRS).

    A footprint that declares no CRS is taken to be in ``target`` already. One that declares
    another CRS is reprojected (its ``crs`` member then names ``target``); one that declares a
    CRS while ``target`` is unknown is refused: there is nothing to reproject to.
    """
    import copy

    import pyproj

    declared = declared_crs(obj)
    if declared is None:
        return obj
    try:
        src = pyproj.CRS.from_user_input(declared)
    except pyproj.exceptions.CRSError:
        raise FootprintError(f"the footprint declares the CRS {declared!r}, which is not a "
                             "known CRS; use EPSG:<code>", source=source) from None
    if not target:
        raise FootprintError(f"the footprint is in {declared} but the site (or cloud) has no "
                             "CRS to reproject it to; give the site its CRS or send the "
                             "footprint in the cloud's own coordinates without a crs member",
                             source=source)
    dst = pyproj.CRS.from_user_input(target)
    if src.equals(dst, ignore_axis_order=True):
        return obj
    transform = pyproj.Transformer.from_crs(src, dst, always_xy=True)
    out = copy.deepcopy(obj)

    def move(coords: Any) -> Any:
        if isinstance(coords, list) and coords and isinstance(coords[0], int | float):
            x, y = transform.transform(float(coords[0]), float(coords[1]))
            if not (math.isfinite(x) and math.isfinite(y)):
                raise FootprintError(f"the footprint lies outside the area where {declared} "
                                     f"can be reprojected to the site's CRS", source=source)
            return [x, y, *coords[2:]]
        if isinstance(coords, list):
            return [move(c) for c in coords]
        return coords

    features = out["features"] if out.get("type") == "FeatureCollection" else [out]
    for feature in features:
        geometry = feature.get("geometry") if isinstance(feature, dict) else None
        if isinstance(geometry, dict):
            geometry["coordinates"] = move(geometry.get("coordinates"))
        if isinstance(feature, dict):
            feature.pop("crs", None)
    name = dst.to_string()
    out["crs"] = {"type": "name", "properties": {"name": name}}
    return out
