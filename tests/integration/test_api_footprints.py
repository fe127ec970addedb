"""Footprints over HTTP: QGIS's one-part MultiPolygon, and a footprint in another CRS than the
site reprojected to it (a site always has a CRS; the refusal without one is a unit test)."""

from __future__ import annotations

import pyproj
import pytest

pytestmark = pytest.mark.integration

SQUARE = [[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0], [0.0, 0.0]]


def _site(client, team, crs):
    r = client.post("/v1/sites", headers=team.auth(), json={"name": "s", "crs": crs})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _structure(client, team, site_id, geometry, **collection):
    return client.post(f"/v1/sites/{site_id}/structures", headers=team.auth(), json={
        "name": "w", "footprint": {"type": "FeatureCollection", **collection, "features": [
            {"type": "Feature", "properties": {}, "geometry": geometry}]}})


def test_a_one_part_multipolygon_is_accepted(client, make_team) -> None:
    team = make_team()
    site = _site(client, team, "EPSG:32719")
    r = _structure(client, team, site, {"type": "MultiPolygon", "coordinates": [[SQUARE]]})
    assert r.status_code == 201, r.text
    r = _structure(client, team, site, {"type": "MultiPolygon",
                                        "coordinates": [[SQUARE], [SQUARE]]})
    assert r.status_code == 422 and "exactly one part" in r.json()["error"]["message"]


def test_a_footprint_in_another_crs_is_reprojected_to_the_sites(client, make_team) -> None:
    team = make_team()
    site = _site(client, team, "EPSG:32631")
    to_l93 = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:2154", always_xy=True)
    x0, y0 = to_l93.transform(2.35, 48.85)
    ring = [[x0 + x, y0 + y] for x, y in SQUARE]
    r = _structure(client, team, site, {"type": "Polygon", "coordinates": [ring]},
                   crs={"type": "name", "properties": {"name": "EPSG:2154"}})
    assert r.status_code == 201, r.text
    stored = r.json()["footprint"]
    assert stored["crs"]["properties"]["name"] == "EPSG:32631"
    utm = pyproj.Transformer.from_crs("EPSG:2154", "EPSG:32631", always_xy=True)
    got = stored["features"][0]["geometry"]["coordinates"][0]
    for (x, y), (u, v) in zip(got, ring, strict=True):
        assert (x, y) == pytest.approx(utm.transform(u, v), abs=1e-3)
