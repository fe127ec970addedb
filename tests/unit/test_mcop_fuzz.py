"""Projector fuzzing: random footprints through parse_footprint, crop_to_footprint and
project_cloud give a valid MCOP image or a PirqaInputError — never another exception, never a
hang (hypothesis deadline per example), never unbounded memory (tracemalloc peak).

tests/unit/test_io_fuzz.py fuzzes the readers; this file fuzzes the other half of what a
projection job does with client input (the footprint a client stores on a structure).
"""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapes import wall_along_curve

from pirqa.errors import PirqaInputError
from pirqa.mcop import Footprint, McopImage, crop_to_footprint, parse_footprint, project_cloud

FUZZ = settings(max_examples=80, deadline=8_000, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
# whatever the footprint, the projector must not allocate more than this for a 2 m wall
MEMORY_LIMIT = 400 * 2**20
ORIGIN = (500000.0, 8600000.0, 3200.0)
LINE = np.array([[0.0, 0.0], [2.0, 0.0]])


@pytest.fixture(scope="module")
def cloud():
    wall = wall_along_curve(LINE, thickness=0.4, height=0.8, step=0.05, origin=ORIGIN)
    # compile the kernels once, outside the timed examples
    fp = parse_footprint(_feature("LineString", (LINE + np.asarray(ORIGIN[:2])).tolist()))
    project_cloud(wall, fp, pixel_size=0.05)
    return wall


def _feature(gtype, coords, props=None):
    return {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": props or {},
        "geometry": {"type": gtype, "coordinates": coords}}]}


# ------------------------------------------------------------------ random GeoJSON structure

JSON_LEAF = (st.none() | st.booleans() | st.integers(-10**20, 10**20)
             | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
JSON = st.recursive(JSON_LEAF, lambda inner: st.lists(inner, max_size=5)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=5), max_leaves=25)
TYPES = st.sampled_from(["FeatureCollection", "Feature", "LineString", "Polygon", "Point",
                         "MultiPolygon", "GeometryCollection", "", None, 7])


@st.composite
def geojson_like(draw):
    """Objects shaped roughly like a footprint, with any part replaced by junk."""
    coords = draw(st.one_of(JSON, st.lists(st.lists(st.floats(-1e3, 1e3), max_size=4),
                                           max_size=6)))
    geometry = draw(st.one_of(JSON, st.fixed_dictionaries(
        {"type": TYPES, "coordinates": st.one_of(st.just(coords), st.just([coords]), JSON)})))
    props = draw(st.one_of(st.none(), JSON, st.fixed_dictionaries(
        {}, optional={"expected_height_m": JSON_LEAF, "ground_z": JSON_LEAF})))
    feature = draw(st.one_of(JSON, st.fixed_dictionaries(
        {"type": TYPES, "geometry": st.just(geometry), "properties": st.just(props)})))
    return draw(st.one_of(JSON, st.just(feature), st.fixed_dictionaries(
        {"type": TYPES, "features": st.one_of(st.lists(st.just(feature), max_size=3), JSON)})))


@FUZZ
@given(obj=geojson_like())
def test_random_geojson_parses_or_raises_input_error(obj):
    try:
        fp = parse_footprint(obj, source="footprint")
    except PirqaInputError as exc:
        assert exc.message and exc.source == "footprint"
        return
    assert isinstance(fp, Footprint)
    assert fp.coords.ndim == 2 and fp.coords.shape[1] == 2 and np.isfinite(fp.coords).all()
    assert len(fp.coords) >= (3 if fp.closed else 2)


# ------------------------------------------------------------------ random geometry, projected

EXTREME = st.sampled_from([1e-9, 1e5, -1e6, 1e9, 1e15, 1e300, -1e300, math.nan, math.inf,
                           -math.inf])


@st.composite
def footprints(draw):
    """Walls drawn along the cloud, rings around it, or any vertices; some made extreme."""
    mode = draw(st.sampled_from(["line", "ring", "free"]))
    n = draw(st.integers(2, 8))
    if mode == "line":  # left to right along the wall, wobbling: never self-crossing
        xs = sorted(draw(st.lists(st.floats(-3.0, 5.0), min_size=n, max_size=n)))
        local = [[x, draw(st.floats(-1.0, 1.0))] for x in xs]
    elif mode == "ring":  # star-shaped around the wall's middle
        angles = sorted(draw(st.lists(st.floats(0.0, 2 * math.pi), min_size=n + 1,
                                      max_size=n + 1, unique=True)))
        local = [[1.0 + r * math.cos(a), r * math.sin(a)] for a in angles
                 for r in [draw(st.floats(0.3, 4.0))]]
    else:
        local = [[draw(st.floats(-8.0, 8.0)), draw(st.floats(-8.0, 8.0))] for _ in range(n)]
    closed = mode == "ring" or (mode == "free" and draw(st.booleans()))
    if draw(st.integers(0, 3)) == 0:
        local[draw(st.integers(0, len(local) - 1))][draw(st.integers(0, 1))] = draw(EXTREME)
    # world coordinates like a client's (UTM); huge values stay huge
    world = [[x + ORIGIN[0], y + ORIGIN[1]] for x, y in local]
    if closed:
        geometry = ("Polygon", [world + world[:1]])
    else:
        geometry = ("LineString", world)
    props = draw(st.fixed_dictionaries({}, optional={
        "expected_height_m": st.floats(0.01, 50) | st.sampled_from([1e9, 1e300, -1.0, 0.0]),
        "ground_z": st.floats(-10, 10).map(lambda z: z + ORIGIN[2])
                    | st.sampled_from([1e12, -1e12])}))
    return _feature(*geometry, props)


PROJECTION = st.fixed_dictionaries({
    "pixel_size": st.sampled_from([0.05, 0.1, 0.5]),
    "height_px": st.none() | st.sampled_from([32, 64, 256]),
    "guide": st.none() | st.floats(0.05, 100.0),
    "buffer_m": st.sampled_from([0.0, 1.5, 50.0]),
})


def project_like_the_task(cloud, obj, *, pixel_size, height_px, guide, buffer_m):
    """What services/projector does with a stored footprint: parse, crop, project."""
    fp = parse_footprint(obj, source="structure footprint")
    cropped = crop_to_footprint(cloud, fp, buffer_m=buffer_m)
    return project_cloud(cropped, fp, pixel_size=pixel_size, height_px=height_px, guide=guide,
                         camera_distance=0.25)


def assert_valid_image(image: McopImage) -> None:
    c, h, w = image.channels.shape
    assert c == 5 and h >= 32 and w >= 2
    # a footprint that sees none of the points still gives a well-formed (empty) image
    assert image.mask.shape == (h, w)
    rgb, depth, rot = image.channels[:3], image.channels[3], image.channels[4]
    assert np.isfinite(depth[image.mask]).all() and (depth[image.mask] >= 0).all()
    assert np.isinf(depth[~image.mask]).all()
    assert np.isfinite(rgb[:, image.mask]).all()
    np.testing.assert_allclose(rot.sum(axis=0), math.pi, atol=1e-3)


@FUZZ
@given(obj=footprints(), opts=PROJECTION)
def test_random_footprints_project_or_raise_input_error(cloud, obj, opts):
    tracemalloc.start()
    try:
        image = project_like_the_task(cloud, obj, **opts)
    except PirqaInputError as exc:
        assert exc.message
        image = None
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < MEMORY_LIMIT, f"{peak / 2**20:.0f} MiB for a footprint {obj}"
    if image is not None:
        assert_valid_image(image)


@pytest.mark.parametrize("length_m", [2e4, 1e5, 1e7, 1e12])
def test_vast_footprint_is_refused_before_allocating(cloud, length_m):
    """A footprint kilometres long around a 2 m wall: a clear error, not gigabytes."""
    coords = [[ORIGIN[0] - 1.0, ORIGIN[1]], [ORIGIN[0] + length_m, ORIGIN[1]]]
    tracemalloc.start()
    try:
        with pytest.raises(PirqaInputError):
            project_like_the_task(cloud, _feature("LineString", coords), pixel_size=0.05,
                                  height_px=None, guide=None, buffer_m=1.5)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < MEMORY_LIMIT


def test_footprint_along_the_wall_projects(cloud):
    """The fuzzed path is not vacuous: a sensible footprint gives an image."""
    obj = _feature("LineString", (LINE + np.asarray(ORIGIN[:2])).tolist())
    image = project_like_the_task(cloud, obj, pixel_size=0.05, height_px=None, guide=None,
                                  buffer_m=1.5)
    assert_valid_image(image)
    assert image.mask.sum() > 100
