"""Teams, keys, sites and structures over HTTP on the real PostgreSQL; errors are JSON."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
from api_helpers import WALL_FOOTPRINT

from pirqa.errors import PirqaInputError

pytestmark = pytest.mark.integration


def test_bootstrap_with_the_cli(pg_url, client, tmp_path) -> None:
    env = {"PIRQA_DATABASE_URL": pg_url, "PIRQA_DATA_DIR": str(tmp_path), "PATH": "/usr/bin"}
    team = "cli-team-" + tmp_path.name[-8:]
    made = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", "create-team", team],
                          env=env, capture_output=True, text=True, check=True)
    assert team in made.stdout
    out = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", "create-key", "--team",
                          team, "--role", "member"], env=env, capture_output=True, text=True,
                         check=True)
    key = out.stdout.strip().splitlines()[-1]
    me = client.get("/v1/me", headers={"Authorization": f"Bearer {key}"})
    assert me.status_code == 200
    assert me.json()["team"]["name"] == team and me.json()["key"]["role"] == "member"
    assert me.json()["key"]["prefix"] == key[:11] and key not in me.text
    again = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", "create-team", team],
                           env=env, capture_output=True, text=True)
    assert again.returncode == 2 and "exists already" in again.stderr


def test_admin_functions_refuse_bad_input(pg_url, capsys) -> None:
    from pirqa.cli import main
    from pirqa.commands.admin import create_key, create_team

    with pytest.raises(PirqaInputError, match="not a usable team name"):
        create_team(pg_url, "../etc")
    with pytest.raises(PirqaInputError, match="unknown role"):
        create_key(pg_url, team="x", role="admin")
    with pytest.raises(PirqaInputError, match="create-team no-such-team"):
        create_key(pg_url, team="no-such-team", role="member")
    import os

    os.environ["PIRQA_DATABASE_URL"] = pg_url  # get_settings() is cached: set it, then clear
    from pirqa.config import get_settings

    get_settings.cache_clear()
    try:
        assert main(["admin", "migrate"]) == 0
        assert "up to date" in capsys.readouterr().out
    finally:
        del os.environ["PIRQA_DATABASE_URL"]
        get_settings.cache_clear()


def test_keys_are_checked(client, make_team) -> None:
    team = make_team(roles=("member",))
    for headers in ({}, {"Authorization": "Basic abc"}, {"Authorization": "Bearer pq_wrong"},
                    {"Authorization": "Bearer " + team.keys["member"] + "x"}):
        r = client.get("/v1/sites", headers=headers)
        assert r.status_code == 401
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.json()["error"]["code"] == "unauthorized"
    keys = client.get("/v1/keys", headers=team.auth()).json()["items"]
    assert [k["prefix"] for k in keys] == [team.keys["member"][:11]]
    assert "key" not in keys[0] and "key_hash" not in keys[0]


def test_revoked_key_fails(client, make_team, pg_engine) -> None:
    from sqlalchemy import update

    from pirqa.db import ApiKey, utcnow

    team = make_team(roles=("member",))
    assert client.get("/v1/sites", headers=team.auth()).status_code == 200
    with pg_engine.begin() as conn:
        conn.execute(update(ApiKey).where(ApiKey.team_id == team.id).values(revoked_at=utcnow()))
    assert client.get("/v1/sites", headers=team.auth()).status_code == 401


def test_operator_manages_teams(client, make_team) -> None:
    ops = make_team(roles=("operator", "member"))
    name = "made-by-op-" + ops.id[:8]
    r = client.post("/v1/teams", json={"name": name}, headers=ops.auth("operator"))
    assert r.status_code == 201
    new = r.json()
    assert client.post("/v1/teams", json={"name": name},
                       headers=ops.auth("operator")).status_code == 409
    k = client.post(f"/v1/teams/{new['id']}/keys", json={"role": "viewer"},
                    headers=ops.auth("operator"))
    assert k.status_code == 201 and k.json()["key"].startswith("pq_")
    viewer = {"Authorization": f"Bearer {k.json()['key']}"}
    assert client.get("/v1/me", headers=viewer).json()["team"]["id"] == new["id"]
    assert name in [t["name"] for t in client.get("/v1/teams?limit=1000",
                                                  headers=ops.auth("operator")).json()["items"]]
    r = client.post("/v1/teams", json={"name": "nope"}, headers=ops.auth("member"))
    assert r.status_code == 403 and "operator" in r.json()["error"]["message"]
    assert client.get(f"/v1/teams/{new['id']}", headers=ops.auth("member")).status_code == 403


def test_sites_crud(client, make_team) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    r = client.post("/v1/sites", headers=h, json={"name": "Huaca del Sol", "crs": "EPSG:32717",
                                                  "description": "adobe platform"})
    assert r.status_code == 201, r.text
    site = r.json()
    assert (site["crs"], site["crs_epsg"], site["team_id"]) == ("EPSG:32717", 32717, team.id)
    assert client.get(f"/v1/sites/{site['id']}", headers=h).json() == site
    wkt = client.post("/v1/sites", headers=h, json={
        "name": "proj", "crs": "+proj=utm +zone=19 +south +datum=WGS84 +units=m"})
    assert wkt.status_code == 201 and wkt.json()["crs_epsg"] in (32719, None)
    r = client.patch(f"/v1/sites/{site['id']}", headers=h, json={"description": "restored"})
    assert r.status_code == 200 and r.json()["description"] == "restored"
    assert r.json()["name"] == "Huaca del Sol"
    listed = client.get("/v1/sites", headers=h).json()["items"]
    assert [s["id"] for s in listed] == [site["id"], wkt.json()["id"]]
    assert client.delete(f"/v1/sites/{site['id']}", headers=h).status_code == 204
    r = client.get(f"/v1/sites/{site['id']}", headers=h)
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


@pytest.mark.parametrize("crs", ["EPSG:99999", "not a crs", "+proj=nowhere"])
def test_unknown_crs_is_422(client, make_team, crs) -> None:
    team = make_team(roles=("member",))
    r = client.post("/v1/sites", headers=team.auth(), json={"name": "x", "crs": crs})
    assert r.status_code == 422
    err = r.json()["error"]
    assert "unknown coordinate reference system" in err["message"] and "EPSG" in err["message"]
    assert client.get("/v1/sites", headers=team.auth()).json()["items"] == []


def _site(client, h) -> str:
    r = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"})
    assert r.status_code == 201
    return r.json()["id"]


def test_structures_crud(client, make_team) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    site_id = _site(client, h)
    r = client.post(f"/v1/sites/{site_id}/structures", headers=h, json={
        "name": "north wall", "footprint": WALL_FOOTPRINT, "expected_height_m": 2.5,
        "notes": "eroded at the top"})
    assert r.status_code == 201, r.text
    st = r.json()
    assert (st["site_id"], st["expected_height_m"], st["footprint"]) == (site_id, 2.5,
                                                                          WALL_FOOTPRINT)
    # the height may come from the footprint's properties instead
    fp = copy.deepcopy(WALL_FOOTPRINT)
    fp["features"][0]["properties"]["expected_height_m"] = 3.0
    r2 = client.post(f"/v1/sites/{site_id}/structures", headers=h,
                     json={"name": "south wall", "footprint": fp})
    assert r2.status_code == 201 and r2.json()["expected_height_m"] == 3.0
    assert [s["name"] for s in client.get(f"/v1/sites/{site_id}/structures",
                                          headers=h).json()["items"]] == ["north wall",
                                                                          "south wall"]
    square = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
              "geometry": {"type": "Polygon",
                           "coordinates": [[[0, 0], [5, 0], [5, 5], [0, 5], [0, 0]]]}}]}
    r = client.patch(f"/v1/structures/{st['id']}", headers=h,
                     json={"footprint": square, "notes": None})
    assert r.status_code == 200
    assert r.json()["footprint"]["features"][0]["geometry"]["type"] == "Polygon"
    assert r.json()["notes"] is None and r.json()["expected_height_m"] == 2.5
    assert client.get(f"/v1/structures/{st['id']}", headers=h).json() == r.json()
    assert client.delete(f"/v1/structures/{st['id']}", headers=h).status_code == 204
    assert client.get(f"/v1/structures/{st['id']}", headers=h).status_code == 404
    # deleting the site takes its structures along
    assert client.delete(f"/v1/sites/{site_id}", headers=h).status_code == 204
    assert client.get(f"/v1/structures/{r2.json()['id']}", headers=h).status_code == 404


BAD_FOOTPRINTS = [
    ({"type": "Point", "coordinates": [0, 0]}, "FeatureCollection"),
    ({"type": "FeatureCollection", "features": []}, "exactly one Feature"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
      "geometry": {"type": "Point", "coordinates": [1, 2]}}]}, "unsupported footprint geometry"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
      "geometry": {"type": "LineString", "coordinates": [[0, 0]]}}]}, "at least two"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
      "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [4, 4], [4, 0], [0, 2]]]}}]},
     "intersects itself"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
      "geometry": {"type": "LineString", "coordinates": "abc"}}]}, "coordinates"),
]


@pytest.mark.parametrize(("footprint", "words"), BAD_FOOTPRINTS)
def test_malformed_footprint_is_422(client, make_team, footprint, words) -> None:
    team = make_team(roles=("member",))
    site_id = _site(client, team.auth())
    r = client.post(f"/v1/sites/{site_id}/structures", headers=team.auth(),
                    json={"name": "w", "footprint": footprint})
    assert r.status_code == 422, r.text
    assert words in r.json()["error"]["message"]
    assert client.get(f"/v1/sites/{site_id}/structures",
                      headers=team.auth()).json()["items"] == []


def test_footprint_that_is_not_an_object_is_422(client, make_team) -> None:
    team = make_team(roles=("member",))
    site_id = _site(client, team.auth())
    r = client.post(f"/v1/sites/{site_id}/structures", headers=team.auth(),
                    json={"name": "w", "footprint": "LINESTRING(0 0, 1 1)"})
    assert r.status_code == 422
    assert r.json()["error"]["message"].startswith("footprint:")


@pytest.mark.parametrize(("method", "path", "kwargs", "status"), [
    ("get", "/v1/no-such-route", {}, 404),
    ("delete", "/v1/sites", {}, 405),
    ("post", "/v1/sites", {"content": b"{not json", "headers": {
        "content-type": "application/json"}}, 400),  # not JSON at all: 400, as the spec says
    ("post", "/v1/sites", {"json": {"name": "x"}}, 422),
    ("post", "/v1/sites", {"json": {"name": "x", "crs": "EPSG:4326", "colour": "red"}}, 422),
    ("get", "/v1/sites?limit=0", {}, 422),
    ("get", "/v1/sites/does-not-exist", {}, 404),
])
def test_every_error_is_json(client, make_team, method, path, kwargs, status) -> None:
    team = make_team(roles=("member",))
    headers = {**team.auth(), **kwargs.pop("headers", {})}
    r = getattr(client, method)(path, headers=headers, **kwargs) if method != "post" else \
        client.post(path, headers=headers, **kwargs)
    assert r.status_code == status
    assert r.headers["content-type"].startswith("application/json")
    err = r.json()["error"]
    assert set(err) >= {"code", "message"} and len(err["message"]) > 10


def test_health_metrics_openapi(client) -> None:
    h = client.get("/healthz")
    assert h.status_code == 200 and h.json() == {"status": "ok", "database": "ok",
                                                 "store": "ok"}
    client.get("/v1/sites")  # one more request to count
    m = client.get("/metrics")
    assert m.status_code == 200 and "pirqa_http_requests" in m.text
    client.get("/v1/sites/some-id")
    client.get("/v1/sites/other-id")
    routes = {line.split('route="')[1].split('"')[0]
              for line in client.get("/metrics").text.splitlines()
              if line.startswith("pirqa_http_requests_total{")}
    assert "/v1/sites/{site_id}" in routes  # route templates, never ids
    assert not any("some-id" in r or "other-id" in r for r in routes)
    spec = client.get("/openapi.json").json()
    for path in ("/v1/sites", "/v1/sites/{site_id}", "/v1/sites/{site_id}/structures",
                 "/v1/uploads", "/v1/uploads/{upload_id}/parts/{n}",
                 "/v1/uploads/{upload_id}/commit", "/v1/jobs", "/v1/jobs/{job_id}",
                 "/v1/jobs/{job_id}/cancel", "/v1/jobs/{job_id}/artifacts", "/healthz"):
        assert path in spec["paths"]
    assert "bearer" in client.get("/openapi.json").text.lower()


def test_health_reports_a_store_that_is_down(api_settings, pg_engine, tmp_path) -> None:
    import shutil

    from fastapi.testclient import TestClient

    from pirqa.storage import LocalStore
    from services.api.main import create_app

    store = LocalStore(tmp_path / "objects", secret_key="k")
    app = create_app(api_settings, store=store, engine=pg_engine)
    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 200
        shutil.rmtree(tmp_path / "objects" / "tmp")
        (tmp_path / "objects" / "tmp").write_text("not a folder")
        r = c.get("/healthz")
    assert r.status_code == 503
    assert r.json()["error"]["message"] == "not ready: store unreachable"
    assert r.json()["error"]["checks"] == {"database": "ok", "store": "unreachable"}


def test_oversized_json_bodies_are_413(client, make_team) -> None:
    from services.api.main import MAX_JSON_BODY

    team = make_team(roles=("member",))
    big = b'{"name": "' + b"x" * (MAX_JSON_BODY + 1) + b'", "crs": "EPSG:4326"}'
    h = {**team.auth(), "content-type": "application/json"}

    def chunks():
        for i in range(0, len(big), 1 << 20):
            yield big[i:i + (1 << 20)]

    for body in (big, chunks()):  # with and without a Content-Length
        r = client.post("/v1/sites", content=body, headers=h)
        assert r.status_code == 413
        assert r.json()["error"]["code"] == "too_large"
        assert "POST /v1/uploads" in r.json()["error"]["message"]
    assert client.get("/v1/sites", headers=team.auth()).json()["items"] == []
