"""Every list endpoint answers pages: ``{"items", "total", "next"}`` and a ``Link`` header, the
next link keeps the filters, the pages together are the whole list in order; the OpenAPI
schema says so; ``pirqa.client`` follows the links of a live ``pirqa serve``."""

from __future__ import annotations

import os
import uuid
from datetime import timedelta

import pytest
from api_helpers import WALL_FOOTPRINT, upload_bytes
from fixtures_services import start_api

from pirqa import jobs
from pirqa.client import PirqaClient
from pirqa.db import Webhook, WebhookDelivery, make_sessionmaker, utcnow
from pirqa.storage import artifact_key

pytestmark = pytest.mark.integration

N = 3  # rows made of each kind


@pytest.fixture
def world(client, make_team, pg_engine, local_store):
    """A team with N of every listed thing; ``paths`` maps each list path to its N."""
    from services.api.models import service as models

    team = make_team()
    h = team.auth()
    op = team.auth("operator")
    sites = [client.post("/v1/sites", headers=h, json={"name": f"s{i}", "crs": "EPSG:32719"})
             .json() for i in range(N)]
    site = sites[0]["id"]
    structures = [client.post(f"/v1/sites/{site}/structures", headers=h,
                              json={"name": f"w{i}", "footprint": WALL_FOOTPRINT}).json()
                  for i in range(N)]
    ups = [upload_bytes(client, h, b"ply\nformat ascii 1.0\n" * (10 + i)) for i in range(N)]
    job_ids = [client.post("/v1/jobs", headers=h, json={
        "kind": "project", "structure_id": structures[0]["id"], "upload_id": ups[i]["id"]})
        .json()["id"] for i in range(N)]
    client.post("/v1/jobs", headers=h, json={  # one on another structure, not in the filter
        "kind": "project", "structure_id": structures[1]["id"], "upload_id": ups[0]["id"]})
    hooks = [client.post("/v1/webhooks", headers=h, json={"url": f"http://127.0.0.1:9/h{i}"})
             .json()["id"] for i in range(N)]
    job = job_ids[0]
    before_models = client.get("/v1/models", headers=h).json()["total"]
    before_teams = client.get("/v1/teams", headers=op).json()["total"]
    with make_sessionmaker(pg_engine)() as s:
        for i in range(N):
            models.create(s, team_id=team.id, name=f"m{i}")
        jobs.start_attempt(s, job, task_id="w")
        for i in range(N):
            key = artifact_key(team.id, job, f"a{i}.png")
            local_store.put_bytes(key, b"png", content_type="image/png")
            jobs.put_artifact(s, job_id=job, name=f"a{i}.png", key=key,
                              content_type="image/png", size_bytes=3)
        now = utcnow()
        for i in range(N):
            s.add(WebhookDelivery(team_id=team.id, webhook_id=hooks[0], job_id=job,
                                  job_finished_at=now + timedelta(seconds=i),
                                  event="job.succeeded", payload={}))
        s.commit()
    for _ in range(N):
        make_team(roles=())
    paths = {
        "/v1/sites": N, f"/v1/sites/{site}/structures": N, "/v1/uploads": N, "/v1/jobs": N + 1,
        f"/v1/jobs?structure_id={structures[0]['id']}&kind=project": N,
        "/v1/webhooks": N, f"/v1/webhooks/{hooks[0]}/deliveries": N,
        "/v1/keys": 3, f"/v1/teams/{team.id}/keys": 3, f"/v1/jobs/{job}/artifacts": N,
        "/v1/models": before_models + N, "/v1/teams": before_teams + N,
        f"/v1/audit?team_id={team.id}&action=site.create": N,
    }
    return team, paths


def test_every_list_endpoint_pages_with_a_total_and_a_next_link(client, world) -> None:
    team, paths = world
    op = team.auth("operator")
    for path, total in paths.items():
        sep = "&" if "?" in path else "?"
        whole = client.get(f"{path}{sep}limit=1000", headers=op)
        assert whole.status_code == 200, (path, whole.text)
        assert whole.json()["total"] == total, path
        assert len(whole.json()["items"]) == total and whole.json()["next"] is None, path
        assert "link" not in whole.headers, path
        # two rows a page: ceil(total / 2) pages, each linked to the next
        got, url, pages = [], f"{path}{sep}limit=2", 0
        while url is not None:
            r = client.get(url, headers=op)
            assert r.status_code == 200, (url, r.text)
            body = r.json()
            assert body["total"] == total and len(body["items"]) == min(2, total - len(got))
            got += body["items"]
            pages += 1
            if body["next"] is None:
                assert "link" not in r.headers
            else:
                assert r.headers["link"] == f'<{body["next"]}>; rel="next"'
                assert body["next"].startswith(path.split("?")[0] + "?")
                assert f"offset={len(got)}" in body["next"] and "limit=2" in body["next"]
                for pair in path.partition("?")[2].split("&"):  # the filters are kept
                    assert pair in body["next"], (pair, body["next"])
            url = body["next"]
        assert pages == (total + 1) // 2, path
        ids = [x.get("id", x.get("name")) for x in got]
        assert ids == [x.get("id", x.get("name")) for x in whole.json()["items"]], path


def test_pages_of_jobs_are_newest_first_and_an_offset_past_the_end_is_empty(client,
                                                                           world) -> None:
    team, _paths = world
    h = team.auth()
    first = client.get("/v1/jobs?limit=1", headers=h).json()
    assert first["next"] == "/v1/jobs?limit=1&offset=1"
    second = client.get(first["next"], headers=h).json()
    assert first["items"][0]["created_at"] >= second["items"][0]["created_at"]
    past = client.get("/v1/jobs?offset=50", headers=h)
    assert past.json() == {"items": [], "total": N + 1, "next": None}
    assert client.get("/v1/jobs?limit=0", headers=h).status_code == 422
    assert client.get("/v1/jobs?limit=1001", headers=h).status_code == 422


def test_the_openapi_schema_documents_each_page(client) -> None:
    spec = client.get("/openapi.json").json()
    lists = [(path, op) for path, item in spec["paths"].items()
             for method, op in item.items() if method == "get"
             and {"limit", "offset"} <= {p["name"] for p in op.get("parameters", [])}]
    assert {p for p, _ in lists} >= {
        "/v1/jobs", "/v1/sites", "/v1/sites/{site_id}/structures", "/v1/uploads",
        "/v1/models", "/v1/webhooks", "/v1/webhooks/{webhook_id}/deliveries", "/v1/keys",
        "/v1/teams", "/v1/teams/{team_id}/keys", "/v1/audit", "/v1/jobs/{job_id}/artifacts"}
    for path, op in lists:
        ok = op["responses"]["200"]
        assert "Link" in ok["headers"], path
        ref = ok["content"]["application/json"]["schema"]["$ref"].split("/")[-1]
        schema = spec["components"]["schemas"][ref]
        assert set(schema["required"]) == {"items", "total", "next"}, path
        assert schema["properties"]["items"]["type"] == "array", path


@pytest.fixture(scope="module")
def served(pg_url, tmp_path_factory):
    """``pirqa serve`` on the session's database (the one ``client`` uses)."""
    root = tmp_path_factory.mktemp("pages")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update(PIRQA_DATA_DIR=str(root / "var"), PIRQA_DATABASE_URL=pg_url,
               PIRQA_SECRET_KEY="pages-" + uuid.uuid4().hex, PYTHONUNBUFFERED="1")
    proc, url = start_api(env, root / "api.log")
    try:
        yield url
    finally:
        proc.stop()


def test_the_python_client_follows_the_next_links(served, client, world, pg_engine) -> None:
    team, paths = world
    key = team.keys["operator"]
    with PirqaClient(served, key) as api:
        jobs_seen = list(api.pages("/v1/jobs", limit=1))  # N + 1 pages of one
        assert len({j["id"] for j in jobs_seen}) == len(jobs_seen) == N + 1
        assert [j["id"] for j in api.jobs()] == [j["id"] for j in jobs_seen]
        structure = next(p for p in paths if "structure_id=" in p).split("=")[1].split("&")[0]
        assert len(api.jobs(kind="project", structure_id=structure)) == N
        assert {j["structure_id"] for j in api.jobs(structure_id=structure)} == {structure}
        assert [s["name"] for s in api.sites()] == ["s0", "s1", "s2"]
        assert len(api.uploads()) == N
        assert len(api.models()) == paths["/v1/models"]
        art_path = next(p for p in paths if p.endswith("/artifacts"))
        job_id = art_path.split("/")[3]
        assert [a["name"] for a in api.artifacts(job_id)] == ["a0.png", "a1.png", "a2.png"]
        # more than one default page: 105 webhooks, all of them in two requests
        with make_sessionmaker(pg_engine)() as s:
            s.add_all([Webhook(team_id=team.id, url=f"https://example.org/x{i}",
                               secret="whsec_x", created_at=utcnow(), swept_at=utcnow())
                       for i in range(105 - N)])
            s.commit()
        hooks = list(api.pages("/v1/webhooks"))
        assert len(hooks) == 105 and len({h["id"] for h in hooks}) == 105
