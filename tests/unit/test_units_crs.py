"""Units and CRSs: metre settings in a feet CRS, a footprint in another CRS, MultiPolygons."""

from __future__ import annotations

import pyproj
import pytest

from pirqa.errors import FootprintError, PirqaInputError
from pirqa.mcop import parse_footprint
from pirqa.mcop.footprint import declared_crs, in_crs
from pirqa.mcop.project import GuideProfile
from pirqa.mcop.units import Units, crs_units

SQUARE = [[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0], [0.0, 0.0]]


def _collection(geometry: dict, **extra) -> dict:
    return {"type": "FeatureCollection", **extra,
            "features": [{"type": "Feature", "properties": {}, "geometry": geometry}]}


@pytest.mark.parametrize(("crs", "metres"), [
    (None, 1.0), ("EPSG:2154", 1.0), ("EPSG:2992", 0.3048),  # Oregon Lambert, ft
    ("EPSG:2249", 1200 / 3937),  # Massachusetts, US survey feet
])
def test_crs_units(crs, metres) -> None:
    units = crs_units(crs)
    assert units.horizontal == pytest.approx(metres) and units.vertical == pytest.approx(metres)
    assert units.metric == (metres == 1.0)


def test_a_geographic_crs_is_refused_clearly() -> None:
    with pytest.raises(PirqaInputError, match="geographic, in degrees: reproject"):
        crs_units("EPSG:4326")


def test_metre_settings_in_feet() -> None:
    ft = Units(horizontal=0.3048, vertical=0.3048, name="foot")
    assert ft.length(0.02) == pytest.approx(0.065617, rel=1e-4)
    assert ft.height(3.048) == pytest.approx(10.0)
    assert ft.guide([0.3048, 0.6096]) == pytest.approx([1.0, 2.0])
    profile = ft.guide(GuideProfile((0.0, 3.048), (1.524, 3.048)))
    assert profile.distances_m == pytest.approx((0.0, 10.0))
    assert profile.heights_m == pytest.approx((5.0, 10.0))
    assert Units().guide(2.5) == 2.5 and ft.length(None) is None


def test_a_one_part_multipolygon_is_a_polygon() -> None:
    fp = parse_footprint(_collection({"type": "MultiPolygon", "coordinates": [[SQUARE]]}))
    assert fp.closed and len(fp.coords) == 4
    with pytest.raises(FootprintError, match="exactly one part"):
        parse_footprint(_collection({"type": "MultiPolygon", "coordinates": [[SQUARE],
                                                                             [SQUARE]]}))


def test_a_footprint_in_another_crs_is_reprojected() -> None:
    # a square in Lambert-93 declared as such, for a site in UTM 31N
    lon_lat = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:2154", always_xy=True)
    x0, y0 = lon_lat.transform(2.35, 48.85)
    ring = [[x0 + x, y0 + y] for x, y in SQUARE]
    obj = _collection({"type": "Polygon", "coordinates": [ring]},
                      crs={"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::2154"}})
    assert declared_crs(obj) == "EPSG:2154"
    moved = in_crs(obj, "EPSG:32631")
    assert declared_crs(moved) == "EPSG:32631"
    back = pyproj.Transformer.from_crs("EPSG:32631", "EPSG:2154", always_xy=True)
    for (x, y), (u, v) in zip(moved["features"][0]["geometry"]["coordinates"][0], ring,
                              strict=True):
        assert back.transform(x, y) == pytest.approx((u, v), abs=1e-3)
    # the same CRS, or none declared: unchanged
    assert in_crs(obj, "EPSG:2154") is obj
    plain = _collection({"type": "Polygon", "coordinates": [SQUARE]})
    assert in_crs(plain, None) is plain


def test_a_declared_crs_without_a_site_crs_is_refused() -> None:
    obj = _collection({"type": "Polygon", "coordinates": [SQUARE]},
                      crs={"type": "name", "properties": {"name": "EPSG:2154"}})
    with pytest.raises(FootprintError, match="has no CRS to reproject it to"):
        in_crs(obj, None)
    bad = _collection({"type": "Polygon", "coordinates": [SQUARE]},
                      crs={"type": "name", "properties": {"name": "EPSG:999999"}})
    with pytest.raises(FootprintError, match="not a known CRS"):
        in_crs(bad, "EPSG:2154")
