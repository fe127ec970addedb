"""Jobs over HTTP: submit with Idempotency-Key, state as the workers move it, cancel, retry,
artifacts with presigned URLs (model versions: test_api_models.py)."""

from __future__ import annotations

import pytest
from api_helpers import WALL_FOOTPRINT, upload_bytes

from pirqa import jobs
from pirqa.db import make_sessionmaker
from pirqa.storage import artifact_key

pytestmark = pytest.mark.integration


@pytest.fixture
def inputs(client, make_team):
    """A team with a site, a structure and a committed upload."""
    team = make_team()
    h = team.auth()
    site = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"}).json()
    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    up = upload_bytes(client, h, b"ply\nformat ascii 1.0\n" * 10)
    return team, st["id"], up["id"]


def _submit(client, team, structure_id, upload_id, key=None, **extra):
    headers = {**team.auth(), **({"Idempotency-Key": key} if key else {})}
    return client.post("/v1/jobs", headers=headers, json={
        "kind": "project", "structure_id": structure_id, "upload_id": upload_id, **extra})


def test_submit_is_idempotent(client, inputs) -> None:
    team, st, up = inputs
    first = _submit(client, team, st, up, key="submit-1", params={"pixel_size": 0.02})
    assert first.status_code == 202, first.text
    job = first.json()
    assert (job["state"], job["progress"], job["attempts"], job["kind"]) == ("queued", 0.0, 0,
                                                                            "project")
    assert job["params"] == {"pixel_size": 0.02} and first.headers["location"].endswith(job["id"])
    assert job["enqueued_at"] is not None  # sent to the (embedded) broker
    again = _submit(client, team, st, up, key="submit-1", params={"pixel_size": 0.02})
    assert again.status_code == 200 and again.json()["id"] == job["id"]
    other = _submit(client, team, st, up, key="submit-2")
    assert other.status_code == 202 and other.json()["id"] != job["id"]
    clash = _submit(client, team, st, up, key="submit-1", params={"pixel_size": 0.05})
    assert clash.status_code == 409 and job["id"] in clash.json()["error"]["message"]
    without = [_submit(client, team, st, up).json()["id"] for _ in range(2)]
    assert len(set(without)) == 2
    listed = client.get("/v1/jobs", headers=team.auth()).json()["items"]
    assert len(listed) == 4 and listed[0]["id"] == without[1]  # newest first
    assert [j["id"] for j in client.get("/v1/jobs?state=queued&limit=1",
                                        headers=team.auth()).json()["items"]] == [without[1]]


def test_submit_checks_its_inputs(client, inputs, make_team) -> None:
    team, st, up = inputs
    r = client.post("/v1/jobs", headers=team.auth(), json={"kind": "project",
                                                           "structure_id": st})
    assert r.status_code == 422 and "upload_id" in r.json()["error"]["message"]
    r = client.post("/v1/jobs", headers=team.auth(), json={"kind": "paint"})
    assert r.status_code == 422
    r = _submit(client, team, st, "no-such-upload")
    assert r.status_code == 404 and "upload" in r.json()["error"]["message"]
    # another team's structure is not found either
    other = make_team(roles=("member",))
    r = client.post("/v1/jobs", headers=other.auth(), json={
        "kind": "project", "structure_id": st, "upload_id": up})
    assert r.status_code == 404
    r = client.post("/v1/jobs", headers=team.auth(), json={"kind": "project",
                    "structure_id": st, "upload_id": up, "params": [1, 2]})
    assert r.status_code == 422


def test_state_moves_with_the_worker_calls(client, inputs, pg_engine) -> None:
    team, st, up = inputs
    job_id = _submit(client, team, st, up).json()["id"]
    with make_sessionmaker(pg_engine)() as s:
        assert jobs.start_attempt(s, job_id, task_id="t1")
        assert not jobs.start_attempt(s, job_id, task_id="t2")  # a duplicate delivery
        jobs.set_progress(s, job_id, stage="projecting", progress=0.4)
    got = client.get(f"/v1/jobs/{job_id}", headers=team.auth(role="viewer")).json()
    assert (got["state"], got["stage"], got["progress"], got["attempts"]) == (
        "running", "projecting", 0.4, 1)
    with make_sessionmaker(pg_engine)() as s:
        jobs.fail(s, job_id, error="The cloud has no points inside the footprint; check that "
                                   "the footprint is in the cloud's CRS.")
    got = client.get(f"/v1/jobs/{job_id}", headers=team.auth()).json()
    assert got["state"] == "failed" and "footprint" in got["error"]
    r = client.post(f"/v1/jobs/{job_id}/cancel", headers=team.auth())
    assert r.status_code == 409 and "already failed" in r.json()["error"]["message"]
    r = client.post(f"/v1/jobs/{job_id}/retry", headers=team.auth())
    assert r.status_code == 202
    assert (r.json()["state"], r.json()["attempts"], r.json()["error"]) == ("queued", 0, None)
    assert r.json()["enqueued_at"] is not None
    with make_sessionmaker(pg_engine)() as s:
        assert jobs.start_attempt(s, job_id, task_id="t3")
        assert jobs.succeed(s, job_id)
    got = client.get(f"/v1/jobs/{job_id}", headers=team.auth()).json()
    assert (got["state"], got["progress"], got["finished_at"] is not None) == ("succeeded", 1.0,
                                                                               True)
    r = client.post(f"/v1/jobs/{job_id}/retry", headers=team.auth())
    assert r.status_code == 409


def test_cancel(client, inputs, pg_engine) -> None:
    team, st, up = inputs
    job_id = _submit(client, team, st, up).json()["id"]
    r = client.post(f"/v1/jobs/{job_id}/cancel", headers=team.auth())
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert client.post(f"/v1/jobs/{job_id}/cancel", headers=team.auth()).status_code == 200
    with make_sessionmaker(pg_engine)() as s:
        assert not jobs.start_attempt(s, job_id, task_id="late")  # the worker does nothing
    assert client.get(f"/v1/jobs/{job_id}", headers=team.auth()).json()["attempts"] == 0
    # a running job: the worker's next progress report learns about it
    job2 = _submit(client, team, st, up).json()["id"]
    with make_sessionmaker(pg_engine)() as s:
        jobs.start_attempt(s, job2, task_id="w")
    client.post(f"/v1/jobs/{job2}/cancel", headers=team.auth())
    with make_sessionmaker(pg_engine)() as s:
        assert not jobs.set_progress(s, job2, stage="projecting", progress=0.5)
        assert not jobs.succeed(s, job2)
    assert client.get(f"/v1/jobs/{job2}", headers=team.auth()).json()["state"] == "cancelled"


def test_artifacts_list_and_download(client, inputs, pg_engine, local_store) -> None:
    team, st, up = inputs
    job_id = _submit(client, team, st, up).json()["id"]
    assert client.get(f"/v1/jobs/{job_id}/artifacts", headers=team.auth()).json()["items"] == []
    mcop, png = b"MCOP" * 100, b"\x89PNG fake"
    with make_sessionmaker(pg_engine)() as s:
        jobs.start_attempt(s, job_id, task_id="w")
        for name, data, ctype in (("structure.mcop.npz", b"old", "application/x-npz"),
                                  ("structure.mcop.npz", mcop, "application/x-npz"),
                                  ("preview_rgb.png", png, "image/png")):
            key = artifact_key(team.id, job_id, name)
            local_store.put_bytes(key, data, content_type=ctype)
            jobs.put_artifact(s, job_id=job_id, name=name, key=key, content_type=ctype,
                              size_bytes=len(data))
        jobs.succeed(s, job_id)
    listed = client.get(f"/v1/jobs/{job_id}/artifacts", headers=team.auth(role="viewer"))
    assert listed.status_code == 200
    arts = listed.json()["items"]
    assert [(a["name"], a["content_type"], a["size_bytes"]) for a in arts] == [
        ("preview_rgb.png", "image/png", len(png)),
        ("structure.mcop.npz", "application/x-npz", len(mcop))]
    for art, data in zip(arts, (png, mcop), strict=True):
        assert art["url"].startswith("http") and "sig=" in art["url"]
        got = client.get(art["url"])  # the URL alone is the permission
        assert got.status_code == 200 and got.content == data
        assert got.headers["content-type"].startswith(art["content_type"])
    tampered = arts[0]["url"].replace("preview_rgb.png", "structure.mcop.npz")
    assert client.get(tampered).status_code == 403
    r = client.get(f"/v1/jobs/{job_id}/artifacts/structure.mcop.npz", headers=team.auth(),
                   follow_redirects=False)
    assert r.status_code == 307
    assert client.get(r.headers["location"]).content == mcop
    r = client.get(f"/v1/jobs/{job_id}/artifacts/nothing.png", headers=team.auth())
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_concurrent_submits_with_one_key_make_one_job(client, inputs) -> None:
    from concurrent.futures import ThreadPoolExecutor

    team, st, up = inputs
    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(lambda _: _submit(client, team, st, up, key="race"), range(12)))
    assert {r.status_code for r in answers} <= {200, 202}
    assert len({r.json()["id"] for r in answers}) == 1
    assert client.get("/v1/jobs", headers=team.auth()).json()["total"] == 1


# every kind refuses each bad params case at the door, naming the field; nothing is queued
BAD_PARAMS = [
    ("project", {"pixel_size": 5}, "project.params.pixel_size"),
    ("project", {"pixel_size": "0.02"}, "project.params.pixel_size"),
    ("project", {"guide_height": "tall"}, "project.params.guide_height"),
    ("project", {"guide": 2.0}, "project.params.guide"),
    ("complete", {"guide": "tall"}, "complete.params.guide"),
    ("complete", {"guide_height": 500}, "complete.params.guide_height"),
    ("complete", {"mesh": "yes"}, "complete.params.mesh"),
    ("complete", {"tile": 1.5}, "complete.params.tile"),
    ("complete", {"method": "paint"}, "complete.params.method"),
    ("complete", {"adapt_minutes": -1}, "complete.params.adapt_minutes"),
    ("complete", {"min_observed": 1.5}, "complete.params.min_observed"),
    ("train", {"steps": 0}, "train.params.steps"),
    ("train", {"method": "gan"}, "train.params.method"),
    ("train", {"scope": "world"}, "train.params.scope"),
    ("train", {"learning_rate": 0.1}, "train.params.learning_rate"),
    ("index", {"node_points": 10}, "index.params.node_points"),
    ("index", {"node_points": "many"}, "index.params.node_points"),
]


@pytest.mark.parametrize(("kind", "params", "field"), BAD_PARAMS)
def test_bad_params_are_refused_at_submission(client, inputs, kind, params, field) -> None:
    team, st, up = inputs
    body = {"kind": kind, "params": params}
    if kind in ("project", "complete"):
        body |= {"structure_id": st, "upload_id": up}
    if kind == "index":
        body |= {"upload_id": up}
    r = client.post("/v1/jobs", headers=team.auth(), json=body)
    assert r.status_code == 422, r.text
    assert field in r.json()["error"]["message"]
    assert client.get("/v1/jobs", headers=team.auth()).json()["items"] == []


@pytest.mark.parametrize(("kind", "missing"), [("project", "upload_id"),
                                               ("complete", "upload_id"),
                                               ("complete", "structure_id"),
                                               ("index", "upload_id")])
def test_a_job_without_its_inputs_is_refused_at_submission(client, inputs, kind,
                                                           missing) -> None:
    team, st, up = inputs
    body = {"kind": kind, "structure_id": st, "upload_id": up}
    if kind == "index":
        del body["structure_id"]
    del body[missing]
    r = client.post("/v1/jobs", headers=team.auth(), json=body)
    assert r.status_code == 422
    assert f"{kind}.{missing}" in r.json()["error"]["message"]
    assert client.get("/v1/jobs", headers=team.auth()).json()["items"] == []


def test_good_params_of_each_kind_are_stored_as_given(client, inputs) -> None:
    team, st, up = inputs
    guide = {"outline": [[0, 1.5], [4, 2.5]]}
    r = client.post("/v1/jobs", headers=team.auth(), json={
        "kind": "complete", "structure_id": st, "upload_id": up,
        "params": {"guide_height": guide, "method": "telea", "adapt_minutes": 0,
                   "min_observed": 0.2}})
    assert r.status_code == 202, r.text
    assert r.json()["params"] == {"guide_height": {"outline": [[0.0, 1.5], [4.0, 2.5]]},
                                  "method": "telea", "adapt_minutes": 0.0, "min_observed": 0.2}
    # the command line's text forms are accepted too, and stored as values
    r = _submit(client, team, st, up, params={"guide_height": "1.2,1.5"})
    assert r.status_code == 202 and r.json()["params"] == {"guide_height": [1.2, 1.5]}
    r = client.post("/v1/jobs", headers=team.auth(), json={"kind": "train",
                                                           "params": {"steps": 10}})
    assert r.status_code == 202 and r.json()["params"] == {"steps": 10}


def test_the_openapi_schema_shows_each_kinds_params(client) -> None:
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]
    union = body["schema"]
    assert set(union["discriminator"]["mapping"]) == {"project", "complete", "train", "index"}
    components = schema["components"]["schemas"]
    assert {"pixel_size", "guide_height", "camera_distance"} <= set(
        components["ProjectParams"]["properties"])
    assert {"method", "adapt_minutes", "min_observed", "guide_height", "mesh"} <= set(
        components["CompleteParams"]["properties"])
    assert {"steps", "scope", "init_from"} <= set(components["TrainParams"]["properties"])
    assert set(components["IndexParams"]["properties"]) == {"node_points"}
    assert components["CompleteParams"]["additionalProperties"] is False
    site_jobs = schema["paths"]["/v1/sites/{site_id}/jobs"]["post"]
    union = site_jobs["requestBody"]["content"]["application/json"]["schema"]
    assert set(union["discriminator"]["mapping"]) == {"project", "complete"}
    assert "202" in site_jobs["responses"]


def test_jobs_filter_by_structure_and_unknown_query_parameters_are_refused(client, inputs,
                                                                             make_team) -> None:
    team, st, up = inputs
    h = team.auth()
    site = client.post("/v1/sites", headers=h, json={"name": "t", "crs": "EPSG:32719"}).json()
    other = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                        json={"name": "w2", "footprint": WALL_FOOTPRINT}).json()["id"]
    mine = _submit(client, team, st, up).json()["id"]
    theirs = _submit(client, team, other, up).json()["id"]
    got = client.get(f"/v1/jobs?structure_id={st}", headers=h)
    assert got.status_code == 200 and [j["id"] for j in got.json()["items"]] == [mine]
    assert [j["id"] for j in client.get(f"/v1/jobs?structure_id={other}",
                                        headers=h).json()["items"]] == [theirs]
    # a misspelt filter is a 422 naming it, not every job
    r = client.get(f"/v1/jobs?structure={st}", headers=h)
    assert r.status_code == 422 and "structure" in r.json()["error"]["message"]
    assert "structure_id" in r.json()["error"]["message"]  # the ones it takes
    assert client.get("/v1/sites?colour=red", headers=h).status_code == 422
    assert client.get("/v1/sites?limit=5", headers=h).status_code == 200


def test_unparsable_json_is_a_400(client, inputs) -> None:
    team, _, _ = inputs
    r = client.post("/v1/jobs", headers={**team.auth(), "Content-Type": "application/json"},
                    content=b'{"kind": "project",')
    assert r.status_code == 400, r.text
    assert "not valid JSON" in r.json()["error"]["message"]


def test_every_201_says_where_the_new_resource_is(client, make_team) -> None:
    team = make_team(roles=("operator", "member"))
    h = team.auth()
    site = client.post("/v1/sites", headers=h, json={"name": "l", "crs": "EPSG:32719"})
    assert site.status_code == 201
    assert site.headers["location"] == f"/v1/sites/{site.json()['id']}"
    assert client.get(site.headers["location"], headers=h).json()["id"] == site.json()["id"]
    st = client.post(f"/v1/sites/{site.json()['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT})
    assert st.headers["location"] == f"/v1/structures/{st.json()['id']}"
    assert client.get(st.headers["location"], headers=h).status_code == 200
    up = client.post("/v1/uploads", headers=h, json={"filename": "c.ply", "size_bytes": 10,
                                                "sha256": "0" * 64})
    assert up.status_code == 201, up.text
    assert up.headers["location"] == f"/v1/uploads/{up.json()['id']}"
    assert client.get(up.headers["location"], headers=h).status_code == 200
