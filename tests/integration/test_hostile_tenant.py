"""Hardening round two (issue 15): each attack of the red-team pass, replayed as described.

Every test here failed before its fix. They run on the real PostgreSQL database of the suite,
the local store served by the API, and the real S3 server (SeaweedFS) where the finding is
about S3.
"""

from __future__ import annotations

import hashlib
from urllib.parse import urlsplit

import httpx
import pytest
from api_helpers import TEST_MAX_UPLOAD, make_app, sha256_hex
from fastapi.testclient import TestClient
from fixtures_services import seaweed  # noqa: F401 - fixture

pytestmark = pytest.mark.integration


def _tiny_upload(client, h, size: int = 1) -> dict:
    data = b"x" * size
    r = client.post("/v1/uploads", headers=h, json={
        "filename": "scan.ply", "size_bytes": size, "sha256": sha256_hex(data)})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def s3_api(seaweed, api_settings, pg_engine):  # noqa: F811 - fixture
    from pirqa.storage import S3Store

    store = S3Store(endpoint=seaweed.endpoint, access_key=seaweed.access_key,
                    secret_key=seaweed.secret_key, bucket="pirqa-hostile")
    app = make_app(api_settings.replace(max_upload_bytes=50 * 1024 * 1024), store, pg_engine)
    with TestClient(app) as c:
        yield c, store


# ------------------------------------------------- 1. quota bypass through a presigned part


def test_a_presigned_part_url_on_the_local_store_takes_the_parts_size_only(
        client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    up = _tiny_upload(client, h)
    signed = client.post(f"/v1/uploads/{up['id']}/parts/1/url", headers=h).json()
    url = urlsplit(signed["url"])
    # the attack: 1 byte declared, far more sent to the part's URL (under max_upload_bytes)
    big = b"y" * (TEST_MAX_UPLOAD - 10)
    r = client.put(f"{url.path}?{url.query}", content=big)
    assert r.status_code == 422, r.text
    assert "1 byte" in r.json()["error"]["message"]
    # a changed size in the URL breaks the signature
    forged = url.query.replace("size=1", f"size={len(big)}")
    assert forged != url.query
    assert client.put(f"{url.path}?{forged}", content=big).status_code == 403
    # nothing of it was kept, and usage is what was declared
    key = f"teams/{team.id}/uploads/{up['id']}/scan.ply"
    assert local_store.list_parts(key, _multipart_id(client, up)) == []
    assert client.get("/v1/usage", headers=h).json()["storage_bytes"] == 1
    # the right size still goes through
    assert client.put(f"{url.path}?{url.query}", content=b"x").status_code == 200
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 200


def _multipart_id(client, up: dict) -> str:
    from sqlalchemy import select

    from pirqa.db import Upload

    session = client.app.state.sessionmaker()
    try:
        return session.scalar(select(Upload.multipart_id).where(Upload.id == up["id"]))
    finally:
        session.close()


def test_a_presigned_part_url_on_s3_binds_the_content_length(s3_api, make_team) -> None:
    client, store = s3_api
    team = make_team(roles=("member",))
    h = team.auth()
    up = _tiny_upload(client, h)
    signed = client.post(f"/v1/uploads/{up['id']}/parts/1/url", headers=h).json()
    assert signed["size_bytes"] == 1
    big = b"y" * (store.min_part_size + 1)
    r = httpx.put(signed["url"], content=big, timeout=30)
    assert r.status_code == 403, r.status_code
    # neither a short body nor a chunked one without a length slips through
    assert httpx.put(signed["url"], content=b"", timeout=30).status_code == 403
    assert httpx.put(signed["url"], content=iter([b"y" * 100]), timeout=30).status_code == 403
    key = f"teams/{team.id}/uploads/{up['id']}/scan.ply"
    assert store.list_parts(key, _multipart_id(client, up)) == []
    assert client.get("/v1/usage", headers=h).json()["storage_bytes"] == 1
    assert httpx.put(signed["url"], content=b"x", timeout=30).status_code == 200
    c = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
    assert c.status_code == 200, c.text
    assert store.stat(key).size == 1
    assert hashlib.sha256(store.get_bytes(key)).hexdigest() == sha256_hex(b"x")


# ---------------------------------------------------- 3. a leaked key outlives its revocation


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _own_id(client, token: str) -> str:
    listed = client.get("/v1/keys", headers=_bearer(token)).json()["items"]
    return next(k["id"] for k in listed if token.startswith(k["prefix"]))


def test_revoking_a_leaked_key_revokes_every_key_rotated_from_it(client, make_team) -> None:
    team = make_team(roles=("operator", "member"))
    leaked = team.keys["member"]
    leaked_id = _own_id(client, leaked)
    # the attack: the leaked key rotates itself with the longest overlap, again and again
    chain, current, current_id = [], leaked, leaked_id
    for _ in range(5):
        r = client.post(f"/v1/keys/{current_id}/rotate", headers=_bearer(current),
                        json={"overlap_s": 86400})
        assert r.status_code == 201, r.text
        current, current_id = r.json()["key"], r.json()["id"]
        chain.append(current)
    assert all(client.get("/v1/sites", headers=_bearer(k)).status_code == 200
               for k in [leaked, *chain])
    # a key rotates once: a second rotation of the same key would fork the lineage
    again = client.post(f"/v1/keys/{leaked_id}/rotate", headers=_bearer(leaked),
                        json={"overlap_s": 86400})
    assert again.status_code == 409, again.text
    # the team's operator revokes the key it knows leaked: its successors die with it
    r = client.post(f"/v1/keys/{leaked_id}/revoke", headers=team.auth("operator"))
    assert r.status_code == 200, r.text
    live = [k for k in [leaked, *chain]
            if client.get("/v1/sites", headers=_bearer(k)).status_code != 401]
    assert live == []
    assert client.get("/v1/sites", headers=team.auth("operator")).status_code == 200
    events = client.get(f"/v1/audit?action=key.revoke&target_id={leaked_id}",
                        headers=team.auth("operator")).json()["items"]
    assert len(events[0]["details"]["successors_revoked"]) == 5


def test_revoking_a_successor_leaves_its_predecessors_overlap_alone(client, make_team) -> None:
    team = make_team(roles=("member",))
    old = team.keys["member"]
    old_id = _own_id(client, old)
    new = client.post(f"/v1/keys/{old_id}/rotate", headers=_bearer(old),
                      json={"overlap_s": 600}).json()
    newer = client.post(f"/v1/keys/{new['id']}/rotate", headers=_bearer(new["key"]),
                        json={"overlap_s": 600}).json()
    assert client.post(f"/v1/keys/{new['id']}/revoke", headers=_bearer(old)).status_code == 200
    assert client.get("/v1/sites", headers=_bearer(newer["key"])).status_code == 401
    assert client.get("/v1/sites", headers=_bearer(new["key"])).status_code == 401
    assert client.get("/v1/sites", headers=_bearer(old)).status_code == 200


def test_the_lineage_migration_links_existing_rotation_chains() -> None:
    """Keys rotated before the lineage column existed get their chain's first key."""
    from fixtures_services import migrating
    from sqlalchemy import text

    with migrating("pirqa_lineage", "0001") as (upgrade, engine):
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO teams (id, name, created_at) "
                              "VALUES ('t', 't', now())"))
            for kid, parent in [("a", None), ("b", "a"), ("c", "b"), ("z", None)]:
                conn.execute(text(
                    "INSERT INTO api_keys (id, team_id, prefix, key_hash, role, created_at, "
                    "rotated_from_id) VALUES (:id, 't', :id, :id, 'member', now(), :p)"),
                    {"id": kid, "p": parent})
        upgrade()
        with engine.connect() as conn:
            lineage = dict(conn.execute(text("SELECT id, lineage_id FROM api_keys")).all())
    assert lineage == {"a": "a", "b": "a", "c": "a", "z": "z"}


# ------------------------------------------ 4. NUL and NaN: 500s on PostgreSQL, now one 422


def _site(client, h) -> str:
    r = client.post("/v1/sites", headers=h, json={"name": "site", "crs": "EPSG:32718"})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _is_clear_422(r, *, mentions: str) -> None:
    assert r.status_code == 422, (r.status_code, r.text)
    message = r.json()["error"]["message"]
    assert mentions in message, message


ID_ROUTES = ["/v1/sites/{x}", "/v1/structures/{x}", "/v1/uploads/{x}", "/v1/jobs/{x}",
             "/v1/jobs/{x}/artifacts", "/v1/models/{x}", "/v1/keys/{x}/revoke"]


def test_a_nul_in_an_id_or_a_query_is_a_clear_422_on_postgresql(client, make_team) -> None:
    team = make_team()
    h = team.auth("operator")
    for route in ID_ROUTES:
        path = route.format(x="abc%00def")
        method = "POST" if route.endswith("revoke") else "GET"
        _is_clear_422(client.request(method, path, headers=h), mentions="NUL")
    _is_clear_422(client.get("/v1/audit?action=%00", headers=h), mentions="action")
    _is_clear_422(client.get("/v1/audit?target_id=x%00y", headers=h), mentions="NUL")
    # the connection survives: the next request on it is answered
    assert client.get("/v1/sites", headers=h).status_code == 200


def test_a_nul_in_a_json_string_is_a_clear_422_on_postgresql(client, make_team) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    site = _site(client, h)
    cases = [
        ("POST", "/v1/sites", {"name": "a\x00b", "crs": "EPSG:32718"}, "name"),
        ("PATCH", f"/v1/sites/{site}", {"description": "note\x00"}, "description"),
        ("POST", "/v1/uploads", {"filename": "c\x00.ply", "size_bytes": 1,
                                 "sha256": "0" * 64}, "filename"),
        ("POST", f"/v1/sites/{site}/structures",
         {"name": "wall", "notes": "x\x00", "footprint": {"type": "FeatureCollection",
                                                         "features": []}}, "notes"),
    ]
    for method, path, body, field in cases:
        _is_clear_422(client.request(method, path, headers=h, json=body), mentions=field)
    # a NUL in a key of a nested object is found too
    _is_clear_422(client.post("/v1/jobs", headers=h, json={
        "kind": "project", "params": {"pixel\x00size": 1}}), mentions="NUL")


def test_nan_and_infinity_in_a_json_body_are_a_clear_422(client, make_team) -> None:
    team = make_team(roles=("member",))
    h = {**team.auth(), "Content-Type": "application/json"}
    site = _site(client, team.auth())
    for raw in (b'{"kind": "project", "params": {"pixel_size": NaN}}',
                b'{"kind": "project", "params": {"pixel_size": Infinity}}',
                b'{"kind": "project", "params": {"pixel_size": -Infinity}}',
                b'{"kind": "project", "params": {"pixel_size": 1e999}}'):
        _is_clear_422(client.post("/v1/jobs", headers=h, content=raw), mentions="params")
    body = (b'{"name": "w", "expected_height_m": NaN, "footprint": {"type": '
            b'"FeatureCollection", "features": [{"type": "Feature", "properties": {}, '
            b'"geometry": {"type": "LineString", "coordinates": [[0, 0], [NaN, 1]]}}]}}')
    _is_clear_422(client.post(f"/v1/sites/{site}/structures", headers=h, content=body),
                  mentions="finite")


# ------------------------------- 5. a crash inside a commit leaves the upload resumable


class Crash(Exception):
    """The API process dying at this point: the request's transaction is never committed."""


def _crash_at(monkeypatch, store, step: str) -> None:
    from pirqa.storage import LocalStore

    real_complete = store.complete_multipart
    if step == "before":
        def complete(*args, **kwargs):
            raise Crash("killed before complete_multipart")
        monkeypatch.setattr(store, "complete_multipart", complete)
    elif step == "inside" and isinstance(store, LocalStore):
        # the joined object is written, the multipart folder is still there
        real_meta = store._write_meta

        def write_meta(*args, **kwargs):
            real_meta(*args, **kwargs)
            raise Crash("killed inside complete_multipart")
        monkeypatch.setattr(store, "_write_meta", write_meta)
    elif step == "inside":
        # S3 joined the parts; the answer never reached the API
        def complete(*args, **kwargs):
            real_complete(*args, **kwargs)
            raise Crash("killed while S3 completed the upload")
        monkeypatch.setattr(store, "complete_multipart", complete)
    else:  # after: the parts are joined and gone, the row not yet committed
        def sha256(key):
            raise Crash("killed after complete_multipart, before the database commit")
        monkeypatch.setattr(store, "sha256", sha256)


def _commit_events(client, team, upload_id: str) -> int:
    events = client.get(f"/v1/audit?action=upload.commit&target_id={upload_id}",
                        headers=team.auth("operator")).json()
    assert events["total"] == len(events["items"])
    return events["total"]


@pytest.mark.parametrize("backend", ["local", "s3"])
@pytest.mark.parametrize("step", ["before", "inside", "after"])
def test_a_commit_killed_at_any_step_ends_committed_on_the_next_try(
        request, monkeypatch, make_team, backend, step) -> None:
    import random

    if backend == "local":
        client = request.getfixturevalue("client")
        store = client.app.state.store
    else:
        client, store = request.getfixturevalue("s3_api")
    team = make_team(roles=("operator", "member"))
    h = team.auth()
    part = max(store.min_part_size, 1024)
    data = random.Random(7).randbytes(part + 100)
    up = client.post("/v1/uploads", headers=h, json={
        "filename": "scan.ply", "size_bytes": len(data), "sha256": sha256_hex(data)}).json()
    size = up["part_size"]
    for n in (1, 2):
        r = client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h,
                       content=data[(n - 1) * size:n * size])
        assert r.status_code == 200, r.text
    crashing = TestClient(client.app, raise_server_exceptions=False)
    with monkeypatch.context() as m:
        _crash_at(m, store, step)
        assert crashing.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 500
    assert client.get(f"/v1/uploads/{up['id']}", headers=h).json()["state"] == "created"
    # the client retries a part first (it does not know the commit got far): never a 500
    again = client.put(f"/v1/uploads/{up['id']}/parts/2", headers=h, content=data[size:])
    assert again.status_code in (200, 409), again.text
    # then the commit: committed, the object is the file, and committing again changes nothing
    for _ in range(2):
        r = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "committed"
    key = f"teams/{team.id}/uploads/{up['id']}/scan.ply"
    assert store.get_bytes(key) == data
    assert _commit_events(client, team, up["id"]) == 1


# ------------------------------- 6. artifacts and retries ignored the quotas


def _job_inputs(client, h) -> dict:
    from api_helpers import WALL_FOOTPRINT, upload_bytes

    site = _site(client, h)
    st = client.post(f"/v1/sites/{site}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    up = upload_bytes(client, h, b"ply\n" * 10)
    return {"kind": "project", "structure_id": st["id"], "upload_id": up["id"]}


def test_retry_respects_the_queued_jobs_quota(client, make_team) -> None:
    institution, team = make_team(roles=("operator",)), make_team(roles=("member",))
    h = team.auth()
    body = _job_inputs(client, h)
    ids = []
    for _ in range(7):  # seven jobs, each cancelled at once: none queued
        r = client.post("/v1/jobs", headers=h, json=body)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
        assert client.post(f"/v1/jobs/{ids[-1]}/cancel", headers=h).status_code == 200
    client.patch(f"/v1/teams/{team.id}", headers=institution.auth("operator"),
                 json={"quota_queued_jobs": 1})
    # the attack: retry all seven
    codes = [client.post(f"/v1/jobs/{i}/retry", headers=h).status_code for i in ids]
    assert codes == [202] + [429] * 6, codes
    usage = client.get("/v1/usage", headers=h).json()
    assert usage["queued_jobs"] == 1
    r = client.post(f"/v1/jobs/{ids[1]}/retry", headers=h)
    assert "1 queued jobs" in r.json()["error"]["message"] and r.headers["retry-after"]


def test_a_team_at_its_storage_quota_cannot_submit_a_job(client, make_team) -> None:
    institution, team = make_team(roles=("operator",)), make_team(roles=("member",))
    h = team.auth()
    body = _job_inputs(client, h)
    used = client.get("/v1/usage", headers=h).json()["storage_bytes"]
    client.patch(f"/v1/teams/{team.id}", headers=institution.auth("operator"),
                 json={"quota_storage_bytes": used})
    r = client.post("/v1/jobs", headers=h, json=body)
    assert r.status_code == 413, r.text
    assert r.json()["error"]["code"] == "quota_exceeded"
    assert f"{used} of {used} bytes are used" in r.json()["error"]["message"]


def test_artifacts_over_the_storage_quota_fail_the_job_and_are_not_stored(
        make_team, pg_engine, local_store) -> None:
    """The worker's side: an artifact that would take the team over its quota is refused
    before it is stored, and the job fails saying why (a team at its quota ran a complete
    job and ended 17 MB over)."""
    from sqlalchemy import update

    from pirqa import jobs
    from pirqa.db import Team, make_sessionmaker
    from pirqa.errors import PirqaInputError

    team = make_team(roles=("member",))
    with make_sessionmaker(pg_engine)() as s:
        s.execute(update(Team).where(Team.id == team.id).values(quota_storage_bytes=1000))
        s.commit()
        job = jobs.create_job(s, team_id=team.id, kind="project")
        jobs.check_artifact_quota(s, job_id=job.id, name="small.png", size_bytes=600)
        jobs.put_artifact(s, job_id=job.id, name="small.png", key="k/small.png",
                          content_type="image/png", size_bytes=600)
        # overwriting an artifact counts only the difference
        jobs.check_artifact_quota(s, job_id=job.id, name="small.png", size_bytes=900)
        with pytest.raises(PirqaInputError, match="storage quota") as refused:
            jobs.check_artifact_quota(s, job_id=job.id, name="mesh.ply",
                                      size_bytes=17 * 2**20)
        assert "600 of 1000 bytes are used" in str(refused.value)
    assert local_store.list(f"teams/{team.id}/jobs/") == []


# ------------------------------------------ 10. keys made with the CLI were not audited


def test_keys_and_teams_made_with_the_cli_are_audited(pg_url, client, make_team) -> None:
    from pirqa.commands.admin import create_key, create_team

    institution = make_team(roles=("operator",))
    team_id, name = create_team(pg_url, f"cli-audited-{institution.id[:8]}")
    key_id, _token = create_key(pg_url, team=name, role="member")
    h = institution.auth("operator")
    made = client.get(f"/v1/audit?action=key.create&target_id={key_id}", headers=h).json()["items"]
    assert len(made) == 1 and made[0]["actor"].startswith("cli:")
    assert made[0]["details"]["role"] == "member" and made[0]["team_id"] == team_id
    assert client.get(f"/v1/audit?action=team.create&target_id={team_id}",
                      headers=h).json()["total"] == 1


# ----------------------------------------------------------------- 11. input hygiene


def _wall(coords) -> dict:
    return {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {},
        "geometry": {"type": "LineString", "coordinates": coords}}]}


def test_names_and_footprints_are_what_they_look_like(client, make_team) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    # a blank name was stored as ""
    _is_clear_422(client.post("/v1/sites", headers=h, json={"name": " ", "crs": "EPSG:32718"}),
                  mentions="blank")
    site = _site(client, h)
    _is_clear_422(client.patch(f"/v1/sites/{site}", headers=h, json={"name": "   "}),
                  mentions="blank")
    # right-to-left overrides and ANSI escapes make listings lie
    for name in ("wall\u202egnp.exe", "\x1b[31mred\x1b[0m"):
        _is_clear_422(client.post("/v1/sites", headers=h, json={"name": name,
                                                               "crs": "EPSG:32718"}),
                      mentions="control character")
    # string or boolean coordinates were read as numbers
    for coords in ([["0", "0"], ["4", "0"]], [[True, 0], [4, False]]):
        r = client.post(f"/v1/sites/{site}/structures", headers=h,
                        json={"name": "w", "footprint": _wall(coords)})
        _is_clear_422(r, mentions="numbers")
    # a 10^6-vertex footprint was accepted (the structures list then weighed 10.6 MB)
    many = [[i * 1e-3, (i % 2) * 1e-3] for i in range(1_000_000)]
    r = client.post(f"/v1/sites/{site}/structures", headers=h,
                    json={"name": "w", "footprint": _wall(many)})
    _is_clear_422(r, mentions="1,000,000 vertices")
    ok = client.post(f"/v1/sites/{site}/structures", headers=h,
                     json={"name": "  wall  ", "footprint": _wall([[0, 0], [4, 0]])})
    assert ok.status_code == 201 and ok.json()["name"] == "wall"


# ------------------------------- 12. presigned URLs were signed for minio:9000 (compose)


def test_presigned_urls_are_signed_for_the_public_endpoint(seaweed) -> None:  # noqa: F811
    """The services reach the S3 server at one address (here 127.0.0.1), clients at another
    (here localhost, as a public host name would be): URLs name, and are signed for, the
    clients' one, and work there."""
    from urllib.parse import urlsplit

    from pirqa.storage import S3Store

    port = seaweed.endpoint.rsplit(":", 1)[1]
    store = S3Store(endpoint=seaweed.endpoint, access_key=seaweed.access_key,
                    secret_key=seaweed.secret_key, bucket="pirqa-hostile",
                    public_endpoint=f"http://localhost:{port}")
    key = "teams/t/jobs/j/preview.png"
    store.put_bytes(key, b"png bytes")
    url = store.presign_get(key, 60)
    assert urlsplit(url).netloc == f"localhost:{port}"
    assert httpx.get(url, timeout=10).content == b"png bytes"
    put = store.presign_put(key + ".2", 60, size=3)
    assert urlsplit(put).netloc == f"localhost:{port}"
    assert httpx.put(put, content=b"abc", timeout=10).status_code == 200
    assert store.get_bytes(key + ".2") == b"abc"
