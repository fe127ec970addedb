"""Key lifecycle, failed-auth rate limiting, team quotas and the audit log, over HTTP on the
real PostgreSQL (and the machine's Redis for the shared rate-limit buckets)."""

from __future__ import annotations

import time
from datetime import timedelta

import pytest
from api_helpers import WALL_FOOTPRINT, make_app, sha256_hex, upload_bytes
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from pirqa import jobs
from pirqa.db import ApiKey, AuditEvent, Job, Team, make_sessionmaker, utcnow

pytestmark = pytest.mark.integration


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _key_id(client, token: str) -> str:
    return client.get("/v1/me", headers=_bearer(token)).json()["key"]["id"]


# ------------------------------------------------------------------------------ key lifecycle


def test_listing_shows_prefixes_never_secrets(client, make_team) -> None:
    team = make_team()
    r = client.get("/v1/keys", headers=team.auth("viewer"))
    assert r.status_code == 200
    listed = r.json()["items"]
    assert sorted(k["prefix"] for k in listed) == sorted(t[:11] for t in team.keys.values())
    for token in team.keys.values():
        assert token not in r.text and token[11:] not in r.text
    assert all("key" not in k and "key_hash" not in k for k in listed)
    # the operators' view of the team says the same
    r = client.get(f"/v1/teams/{team.id}/keys", headers=team.auth("operator"))
    assert r.status_code == 200 and r.json()["total"] == len(r.json()["items"]) == 3
    assert all(t not in r.text for t in team.keys.values())


def test_revoked_key_fails_at_once(client, make_team) -> None:
    team = make_team()
    viewer_id = _key_id(client, team.keys["viewer"])
    operator_id = _key_id(client, team.keys["operator"])
    # a viewer cannot revoke, a member cannot revoke an operator key
    r = client.post(f"/v1/keys/{viewer_id}/revoke", headers=team.auth("viewer"))
    assert r.status_code == 403
    r = client.post(f"/v1/keys/{operator_id}/revoke", headers=team.auth("member"))
    assert r.status_code == 403
    assert client.get("/v1/sites", headers=team.auth("operator")).status_code == 200

    r = client.post(f"/v1/keys/{viewer_id}/revoke", headers=team.auth("member"))
    assert r.status_code == 200 and r.json()["revoked_at"] is not None
    r = client.get("/v1/sites", headers=team.auth("viewer"))  # the very next request
    assert r.status_code == 401 and "revoked" in r.json()["error"]["message"]
    # revoking again changes nothing; other keys still work
    first = client.get("/v1/keys", headers=team.auth("member")).json()["items"]
    again = client.post(f"/v1/keys/{viewer_id}/revoke", headers=team.auth("member"))
    assert again.status_code == 200
    assert again.json()["revoked_at"] == next(k["revoked_at"] for k in first
                                              if k["id"] == viewer_id)
    assert client.get("/v1/sites", headers=team.auth("member")).status_code == 200


def test_operator_revokes_another_teams_key(client, make_team) -> None:
    institution, team = make_team(roles=("operator",)), make_team(roles=("member",))
    member_id = _key_id(client, team.keys["member"])
    r = client.post(f"/v1/teams/{team.id}/keys/{member_id}/revoke",
                    headers=institution.auth("operator"))
    assert r.status_code == 200
    assert client.get("/v1/me", headers=team.auth("member")).status_code == 401
    # the key id under the wrong team is 404
    r = client.post(f"/v1/teams/{institution.id}/keys/{member_id}/revoke",
                    headers=institution.auth("operator"))
    assert r.status_code == 404


def test_rotation_without_overlap_ends_the_old_key_at_once(client, make_team) -> None:
    team = make_team(roles=("member",))
    old = team.keys["member"]
    old_id = _key_id(client, old)
    r = client.post(f"/v1/keys/{old_id}/rotate", headers=_bearer(old))
    assert r.status_code == 201, r.text
    new = r.json()
    assert new["key"].startswith("pq_") and new["key"] != old
    assert new["rotated_from_id"] == old_id and new["role"] == "member"
    assert client.get("/v1/sites", headers=_bearer(old)).status_code == 401
    assert client.get("/v1/sites", headers=_bearer(new["key"])).status_code == 200
    # the new key is shown once: the listing has its prefix only
    listed = client.get("/v1/keys", headers=_bearer(new["key"]))
    assert new["key"] not in listed.text and new["prefix"] in listed.text
    # a revoked key cannot be rotated
    r = client.post(f"/v1/keys/{old_id}/rotate", headers=_bearer(new["key"]))
    assert r.status_code in (403, 409)


def test_rotation_with_overlap_keeps_the_old_key_for_a_while(client, make_team,
                                                             pg_engine) -> None:
    team = make_team(roles=("operator", "member"))
    member = team.keys["member"]
    member_id = _key_id(client, member)
    # a member rotates only itself; an operator rotates any key of its team
    op_id = _key_id(client, team.keys["operator"])
    assert client.post(f"/v1/keys/{op_id}/rotate", headers=_bearer(member)).status_code == 403
    r = client.post(f"/v1/keys/{member_id}/rotate", headers=team.auth("operator"),
                    json={"overlap_s": 600})
    assert r.status_code == 201, r.text
    new = r.json()["key"]
    assert client.get("/v1/sites", headers=_bearer(member)).status_code == 200
    assert client.get("/v1/sites", headers=_bearer(new)).status_code == 200
    with make_sessionmaker(pg_engine)() as s:
        old = s.get(ApiKey, member_id)
        left = (old.expires_at - utcnow()).total_seconds()
        assert old.revoked_at is None and 590 < left <= 600
        # when the overlap is over, the old key fails
        s.execute(update(ApiKey).where(ApiKey.id == member_id)
                  .values(expires_at=utcnow() - timedelta(seconds=1)))
        s.commit()
    assert client.get("/v1/sites", headers=_bearer(member)).status_code == 401
    assert client.get("/v1/sites", headers=_bearer(new)).status_code == 200
    bad = client.post(f"/v1/keys/{member_id}/rotate", headers=team.auth("operator"),
                      json={"overlap_s": 10**6})
    assert bad.status_code == 422


def test_keys_with_an_expiry_stop_working(client, make_team, pg_engine) -> None:
    team = make_team(roles=("operator",))
    r = client.post(f"/v1/teams/{team.id}/keys", headers=team.auth("operator"),
                    json={"role": "viewer", "expires_in_days": 1})
    assert r.status_code == 201
    created = r.json()
    assert created["expires_at"] is not None
    assert client.get("/v1/sites", headers=_bearer(created["key"])).status_code == 200
    with make_sessionmaker(pg_engine)() as s:
        row = s.get(ApiKey, created["id"])
        assert timedelta(hours=23) < row.expires_at - utcnow() <= timedelta(days=1)
        row.expires_at = utcnow() - timedelta(seconds=1)
        s.commit()
    assert client.get("/v1/sites", headers=_bearer(created["key"])).status_code == 401


# ------------------------------------------------------------------------ failed-auth limits


def _limited_app(api_settings, local_store, pg_engine, **changes):
    return make_app(api_settings.replace(**changes), local_store, pg_engine)


def test_failed_authentication_is_rate_limited_per_address(api_settings, local_store,
                                                           pg_engine, make_team) -> None:
    team = make_team(roles=("member",))
    app = _limited_app(api_settings, local_store, pg_engine, auth_fail_burst=3,
                       auth_fail_per_minute=30)
    assert app.state.auth_limiter.backend == "memory"
    attacker = TestClient(app, client=("203.0.113.7", 4000))
    neighbour = TestClient(app, client=("198.51.100.2", 4000))
    for i in range(3):
        r = attacker.get("/v1/sites", headers=_bearer(f"pq_guess{i:040d}"))
        assert r.status_code == 401
    r = attacker.get("/v1/sites", headers=_bearer("pq_guess" + "9" * 40))
    assert r.status_code == 429, r.text
    wait = int(r.headers["retry-after"])
    assert 1 <= wait <= 2 and r.json()["error"]["code"] == "rate_limited"
    # while blocked, the key is not even looked at (no oracle), a valid one waits too
    assert attacker.get("/v1/sites", headers=team.auth()).status_code == 429
    # no key at all is not a failed authentication, and other addresses are not affected
    assert attacker.get("/v1/sites").status_code == 401
    assert neighbour.get("/v1/sites", headers=team.auth()).status_code == 200
    assert neighbour.get("/v1/sites", headers=_bearer("pq_x" * 12)).status_code == 401
    time.sleep(wait + 0.1)
    assert attacker.get("/v1/sites", headers=team.auth()).status_code == 200


def test_rate_limit_buckets_are_shared_through_redis(api_settings, local_store, pg_engine,
                                                     make_team, redis_db) -> None:
    team = make_team(roles=("member",))
    url = f"redis://127.0.0.1:6379/{redis_db}"
    apps = [_limited_app(api_settings, local_store, pg_engine, auth_fail_burst=2,
                         auth_fail_per_minute=6, ratelimit_url=url) for _ in range(2)]
    assert all(a.state.auth_limiter.backend == "redis" for a in apps)
    addr = (f"192.0.2.{int(time.time()) % 250 + 1}", 1)
    one, two = (TestClient(a, client=addr) for a in apps)
    assert one.get("/v1/me", headers=_bearer("pq_" + "a" * 43)).status_code == 401
    assert two.get("/v1/me", headers=_bearer("pq_" + "b" * 43)).status_code == 401
    # the second API process saw the first one's failures
    r = one.get("/v1/me", headers=team.auth())
    assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 10
    assert two.get("/v1/me", headers=team.auth()).status_code == 429


# ------------------------------------------------------------------------------------ quotas


def test_operator_sets_quotas_and_storage_over_quota_is_413(client, make_team) -> None:
    institution, team = make_team(roles=("operator",)), make_team(roles=("member", "viewer"))
    op = institution.auth("operator")
    # only operators set quotas
    r = client.patch(f"/v1/teams/{team.id}", headers=team.auth(),
                     json={"quota_storage_bytes": 10})
    assert r.status_code == 403
    r = client.patch(f"/v1/teams/{team.id}", headers=op, json={"quota_storage_bytes": 100})
    assert r.status_code == 200 and r.json()["quota_storage_bytes"] == 100
    upload_bytes(client, team.auth(), b"x" * 60)
    r = client.post("/v1/uploads", headers=team.auth(), json={
        "filename": "big.ply", "size_bytes": 50, "sha256": sha256_hex(b"y" * 50)})
    assert r.status_code == 413, r.text
    err = r.json()["error"]
    assert err["code"] == "quota_exceeded"
    assert "60 of 100 bytes are used" in err["message"] and "40 are free" in err["message"]
    fits = client.post("/v1/uploads", headers=team.auth(), json={
        "filename": "small.ply", "size_bytes": 40, "sha256": sha256_hex(b"z" * 40)})
    assert fits.status_code == 201
    usage = client.get("/v1/usage", headers=team.auth("viewer")).json()
    assert (usage["storage_bytes"], usage["quota_storage_bytes"]) == (100, 100)
    # aborting an upload frees its bytes; null removes the limit
    assert client.delete(f"/v1/uploads/{fits.json()['id']}",
                         headers=team.auth()).status_code == 204
    assert client.get(f"/v1/teams/{team.id}/usage", headers=op).json()["storage_bytes"] == 60
    r = client.patch(f"/v1/teams/{team.id}", headers=op, json={"quota_storage_bytes": None})
    assert r.json()["quota_storage_bytes"] is None
    assert client.post("/v1/uploads", headers=team.auth(), json={
        "filename": "big.ply", "size_bytes": 50, "sha256": "0" * 64}).status_code == 201


def test_queued_jobs_over_quota_are_429_with_retry_after(client, make_team, api_settings,
                                                         pg_engine) -> None:
    institution, team = make_team(roles=("operator",)), make_team(roles=("member",))
    h = team.auth()
    site = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"}).json()
    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    up = upload_bytes(client, h, b"ply\n" * 10)
    body = {"kind": "project", "structure_id": st["id"], "upload_id": up["id"]}
    client.patch(f"/v1/teams/{team.id}", headers=institution.auth("operator"),
                 json={"quota_queued_jobs": 2})
    first = [client.post("/v1/jobs", headers=h, json=body) for _ in range(2)]
    assert [r.status_code for r in first] == [202, 202]
    r = client.post("/v1/jobs", headers=h, json=body)
    assert r.status_code == 429, r.text
    assert r.headers["retry-after"] == str(api_settings.quota_retry_after_s)
    assert "2 queued jobs" in r.json()["error"]["message"]
    # an idempotent repeat of an accepted job is still answered
    again = client.post("/v1/jobs", headers={**h, "Idempotency-Key": "k1"}, json=body)
    assert again.status_code == 429
    # once one is no longer queued there is room again
    client.post(f"/v1/jobs/{first[0].json()['id']}/cancel", headers=h)
    assert client.post("/v1/jobs", headers=h, json=body).status_code == 202
    with make_sessionmaker(pg_engine)() as s:
        queued = s.scalars(select(Job).where(Job.team_id == team.id,
                                             Job.state == "queued")).all()
        assert len(queued) == 2


def test_running_jobs_quota_keeps_the_next_job_queued(make_team, pg_engine) -> None:
    team = make_team(roles=("member",))
    factory = make_sessionmaker(pg_engine)
    with factory() as s:
        s.execute(update(Team).where(Team.id == team.id).values(quota_running_jobs=1))
        s.commit()
        a = jobs.create_job(s, team_id=team.id, kind="project")
        b = jobs.create_job(s, team_id=team.id, kind="project")
        jobs.mark_enqueued(s, b.id, task_id="t-b")
        assert jobs.start_attempt(s, a.id, task_id="t-a")
        # the team runs its one job: b stays queued, without a message, for the reconciler
        assert not jobs.start_attempt(s, b.id, task_id="t-b")
        b_row = jobs.get_job(s, b.id)
        assert (b_row.state, b_row.attempts, b_row.enqueued_at, b_row.task_id) == (
            "queued", 0, None, None)
        assert b.id in [j.id for j in jobs.list_stale(s, lost_after_s=0)]
        # another team is not held back
        other = make_team(roles=("member",))
        c = jobs.create_job(s, team_id=other.id, kind="project")
        assert jobs.start_attempt(s, c.id, task_id="t-c")
        assert jobs.succeed(s, a.id)
        assert jobs.start_attempt(s, b.id, task_id="t-b2")
        assert jobs.get_job(s, b.id).state == "running"


# --------------------------------------------------------------------------------- audit log


def test_audit_log_records_who_did_what(client, make_team, pg_engine) -> None:
    institution, team = make_team(roles=("operator",)), make_team(roles=("member", "viewer"))
    h = team.auth()
    member_prefix = team.keys["member"][:11]
    site = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"}).json()
    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    up = upload_bytes(client, h, b"ply\n" * 8)
    job = client.post("/v1/jobs", headers=h, json={
        "kind": "project", "structure_id": st["id"], "upload_id": up["id"]}).json()
    client.post(f"/v1/jobs/{job['id']}/cancel", headers=h)
    client.post(f"/v1/jobs/{job['id']}/retry", headers=h)
    viewer_id = _key_id(client, team.keys["viewer"])
    client.post(f"/v1/keys/{viewer_id}/revoke", headers=h)
    client.delete(f"/v1/structures/{st['id']}", headers=h)
    client.delete(f"/v1/sites/{site['id']}", headers=h)
    client.delete(f"/v1/uploads/{up['id']}", headers=h)
    # a failed write is not an event
    client.post("/v1/sites", headers=h, json={"name": "bad", "crs": "EPSG:0"})

    op = institution.auth("operator")
    assert client.get("/v1/audit", headers=h).status_code == 403
    r = client.get("/v1/audit", headers=op, params={"team_id": team.id, "limit": 100})
    assert r.status_code == 200
    assert r.json()["next"] is None
    events = r.json()["items"][::-1]  # oldest first
    # the team and its keys were made with the admin CLI's functions: audited as the CLI
    made = [e for e in events if e["actor"].startswith("cli:")]
    assert [e["action"] for e in made] == ["team.create", "key.create", "key.create"]
    events = [e for e in events if not e["actor"].startswith("cli:")]
    assert [e["action"] for e in events] == [
        "site.create", "structure.create", "upload.create", "upload.commit", "job.submit",
        "job.cancel", "job.retry", "key.revoke", "structure.delete", "site.delete",
        "upload.delete"]
    assert {e["actor"] for e in events} == {f"key:{member_prefix}"}
    assert all(e["team_id"] == team.id and e["client_addr"] == "testclient" for e in events)
    by_action = {e["action"]: e for e in events}
    assert by_action["job.submit"]["target_id"] == job["id"]
    assert by_action["key.revoke"]["target_id"] == viewer_id
    assert by_action["site.delete"]["target_id"] == site["id"]
    only = client.get("/v1/audit", headers=op, params={"team_id": team.id,
                                                       "action": "job.cancel"}).json()["items"]
    assert [e["target_id"] for e in only] == [job["id"]]
    # operators' own changes are recorded too, under the team they changed
    client.patch(f"/v1/teams/{team.id}", headers=op, json={"quota_queued_jobs": 5})
    client.post(f"/v1/teams/{team.id}/keys", headers=op, json={"role": "viewer"})
    with make_sessionmaker(pg_engine)() as s:
        latest = s.scalars(select(AuditEvent).where(AuditEvent.team_id == team.id)
                           .order_by(AuditEvent.created_at.desc()).limit(2)).all()
        assert [e.action for e in latest] == ["key.create", "team.quota"]
        assert latest[1].details == {"quota_queued_jobs": 5}
        assert latest[0].actor == f"key:{institution.keys['operator'][:11]}"
        # no secret in the log
        for e in s.scalars(select(AuditEvent).where(AuditEvent.team_id == team.id)):
            assert all(t not in str(e.details) for t in team.keys.values())
