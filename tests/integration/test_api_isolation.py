"""Isolation: another team's key gets 404 on every route that takes an id; a viewer cannot
write. The routes are read from the app's own OpenAPI schema, so a new route is covered (or
the test fails asking for a body for it)."""

from __future__ import annotations

import re

import pytest
from api_helpers import TEST_PART_SIZE, WALL_FOOTPRINT, sha256_hex, upload_bytes

from pirqa import jobs
from pirqa.db import make_sessionmaker
from pirqa.storage import artifact_key

pytestmark = pytest.mark.integration

PARAM = re.compile(r"\{(\w+)\}")
# routes of the institution (operators manage every team); a non-operator gets 403 for any id
INSTITUTION = ("/v1/teams", "/v1/audit")


@pytest.fixture(scope="module")
def world(client, make_team, pg_engine, local_store):
    """Team A with one of everything; team B with a key per role."""
    a, b = make_team(), make_team()
    h = a.auth()
    site = client.post("/v1/sites", headers=h, json={"name": "A", "crs": "EPSG:32719"}).json()
    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    committed = upload_bytes(client, h, b"0123456789" * 3)
    data = bytes(TEST_PART_SIZE + 1)
    open_upload = client.post("/v1/uploads", headers=h, json={
        "filename": "open.ply", "size_bytes": len(data), "sha256": sha256_hex(data)}).json()
    job = client.post("/v1/jobs", headers=h, json={
        "kind": "project", "structure_id": st["id"], "upload_id": committed["id"]}).json()
    hook = client.post("/v1/webhooks", headers=h,
                       json={"url": "http://127.0.0.1:9/hook"}).json()
    key = artifact_key(a.id, job["id"], "preview.png")
    local_store.put_bytes(key, b"png", content_type="image/png")
    from services.api.models import service as models

    with make_sessionmaker(pg_engine)() as s:
        jobs.put_artifact(s, job_id=job["id"], name="preview.png", key=key,
                          content_type="image/png", size_bytes=3)
        model = models.create(s, team_id=a.id, name="a-walls")
    ids = {"site_id": site["id"], "structure_id": st["id"], "upload_id": open_upload["id"],
           "n": "1", "job_id": job["id"], "name": "preview.png", "model_id": model.id,
           "team_id": a.id, "key_id": client.get("/v1/me", headers=h).json()["key"]["id"],
           "webhook_id": hook["id"]}
    return a, b, ids


def _bodies(ids) -> dict[tuple[str, str], dict]:
    return {
        ("patch", "/v1/sites/{site_id}"): {"json": {"description": "changed"}},
        ("post", "/v1/sites/{site_id}/structures"): {
            "json": {"name": "intruder", "footprint": WALL_FOOTPRINT}},
        ("post", "/v1/sites/{site_id}/structures/import"): {
            "json": {"footprints": WALL_FOOTPRINT}},
        ("patch", "/v1/structures/{structure_id}"): {"json": {"notes": "changed"}},
        ("put", "/v1/uploads/{upload_id}/parts/{n}"): {"content": bytes(TEST_PART_SIZE)},
        ("post", "/v1/sites"): {"json": {"name": "v", "crs": "EPSG:4326"}},
        ("post", "/v1/uploads"): {"json": {"filename": "v.ply", "size_bytes": 5,
                                           "sha256": "0" * 64}},
        ("post", "/v1/jobs"): {"json": {"kind": "project", "structure_id": ids["structure_id"],
                                        "upload_id": ids["upload_id"]}},
        ("post", "/v1/sites/{site_id}/jobs"): {"json": {
            "kind": "project", "structure_ids": [ids["structure_id"]],
            "upload_id": ids["upload_id"]}},
        ("post", "/v1/teams"): {"json": {"name": "viewer-made"}},
        ("post", "/v1/webhooks"): {"json": {"url": "http://127.0.0.1:9/intruder"}},
        ("post", "/v1/teams/{team_id}/keys"): {"json": {"role": "operator"}},
    }


def _operations(client):
    spec = client.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        for method in ops:
            yield method, path


def _call(client, method, path, ids, headers, bodies):
    url = PARAM.sub(lambda m: ids[m.group(1)], path)
    kwargs = bodies.get((method, path), {})
    if path == "/v1/jobs/events":  # a stream: end it at once (it would last events_max_s, 300 s)
        kwargs = {**kwargs, "params": {"max_s": 0.5}}
    return client.request(method.upper(), url, headers=headers, follow_redirects=False,
                          **kwargs)


def _snapshot(client, a, ids):
    h = a.auth()
    return [client.get(p, headers=h).json() for p in (
        f"/v1/sites/{ids['site_id']}", f"/v1/structures/{ids['structure_id']}",
        f"/v1/uploads/{ids['upload_id']}", f"/v1/jobs/{ids['job_id']}",
        f"/v1/models/{ids['model_id']}", "/v1/sites", "/v1/uploads", "/v1/jobs",
        f"/v1/sites/{ids['site_id']}/structures")]


def test_other_teams_get_404_on_every_route_with_an_id(client, world) -> None:
    a, b, ids = world
    bodies = _bodies(ids)
    before = _snapshot(client, a, ids)
    checked = set()
    for method, path in _operations(client):
        if not PARAM.search(path) or path.startswith(INSTITUTION):
            continue
        for role in ("operator", "member", "viewer"):
            r = _call(client, method, path, ids, b.auth(role), bodies)
            assert r.status_code == 404, (method, path, role, r.status_code, r.text)
            err = r.json()["error"]
            assert err["code"] == "not_found" and "does not exist" in err["message"]
            for value in ids.values():
                if len(value) > 8:  # nothing about A's rows leaks beyond the id asked for
                    assert value not in err["message"] or value in PARAM.sub(
                        lambda m: ids[m.group(1)], path)
        checked.add(path)
    # every resource of the issue is among the routes checked
    for word in ("sites", "structures", "uploads", "jobs", "artifacts", "models"):
        assert any(f"/{word}/" in p or p.endswith(f"/{word}") for p in checked), word
    assert len(checked) >= 15
    assert _snapshot(client, a, ids) == before


def test_institution_routes_need_an_operator(client, world) -> None:
    a, b, ids = world
    bodies = _bodies(ids)
    for method, path in _operations(client):
        if not path.startswith(INSTITUTION):
            continue
        for role in ("member", "viewer"):
            r = _call(client, method, path, ids, b.auth(role), bodies)
            assert r.status_code == 403, (method, path, role, r.text)


def test_viewer_cannot_write(client, world) -> None:
    a, _b, ids = world
    bodies = _bodies(ids)
    before = _snapshot(client, a, ids)
    writes = [(m, p) for m, p in _operations(client) if m != "get"]
    assert len(writes) >= 14
    for method, path in writes:
        r = _call(client, method, path, ids, a.auth("viewer"), bodies)
        assert r.status_code == 403, (method, path, r.status_code, r.text)
        assert r.json()["error"]["code"] == "forbidden"
    assert _snapshot(client, a, ids) == before
    # but it reads everything of its team
    for method, path in _operations(client):
        if method == "get" and not path.startswith(INSTITUTION):
            r = _call(client, method, path, ids, a.auth("viewer"), {})
            if r.status_code == 409:  # the world's upload is open: it has no preview yet
                assert r.json()["error"]["code"] == "upload_not_committed", (path, r.text)
                continue
            assert r.status_code in (200, 307), (path, r.text)


def test_no_key_is_401_everywhere(client, world) -> None:
    _a, _b, ids = world
    bodies = _bodies(ids)
    for method, path in _operations(client):
        if path in ("/healthz",):
            continue
        r = _call(client, method, path, ids, {}, bodies)
        assert r.status_code == 401, (method, path, r.text)
