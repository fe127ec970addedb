"""SQLite serialised where PostgreSQL locks (issue 15, finding 7).

SQLite ignores ``SELECT ... FOR UPDATE``, so on the embedded default 16 parallel submissions
against a queued-jobs quota of 2 were accepted 4 times, and parallel commits of one upload
all ran (duplicate audit events, 500s). A locking read now opens ``BEGIN IMMEDIATE`` (the
database's one write lock), so the quota checks and the commit run one at a time.
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update

from pirqa.commands.admin import create_key, create_team
from pirqa.config import Settings
from pirqa.db import AuditEvent, Job, Team, init_db, make_sessionmaker

FOOTPRINT = {"type": "FeatureCollection", "features": [{
    "type": "Feature", "properties": {},
    "geometry": {"type": "LineString", "coordinates": [[0, 0], [4, 0]]}}]}


@pytest.fixture
def embedded(embedded_settings: Settings):
    from services.api.main import create_app

    init_db(embedded_settings.database_url)
    app = create_app(embedded_settings)
    with TestClient(app) as client:
        url = embedded_settings.database_url
        team_id, name = create_team(url, "racers")
        h = {"Authorization": f"Bearer {create_key(url, team=name, role='member')[1]}"}
        yield app, client, team_id, h
    app.state.engine.dispose()


def _upload(client, h, data: bytes) -> dict:
    up = client.post("/v1/uploads", headers=h, json={
        "filename": "c.ply", "size_bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest()}).json()
    for n in range(1, up["part_count"] + 1):
        size = up["part_size"]
        r = client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h,
                       content=data[(n - 1) * size:n * size])
        assert r.status_code == 200, r.text
    return up


def test_parallel_submissions_respect_the_queued_jobs_quota(embedded) -> None:
    app, client, team_id, h = embedded
    site = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32718"}).json()
    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": FOOTPRINT}).json()
    up = _upload(client, h, b"ply\n" * 10)
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 200
    factory = make_sessionmaker(app.state.engine)
    with factory() as s:
        s.execute(update(Team).where(Team.id == team_id).values(quota_queued_jobs=2))
        s.commit()
    body = {"kind": "project", "structure_id": st["id"], "upload_id": up["id"]}
    with ThreadPoolExecutor(16) as pool:
        codes = list(pool.map(lambda _: client.post("/v1/jobs", headers=h,
                                                    json=body).status_code, range(16)))
    with factory() as s:
        queued = s.scalar(select(func.count()).select_from(Job).where(
            Job.team_id == team_id, Job.state == "queued"))
    print(f"16 parallel submissions, quota 2: {codes.count(202)} accepted, {queued} queued")
    assert sorted(codes) == [202, 202] + [429] * 14, codes
    assert queued == 2


def test_parallel_commits_of_one_upload_commit_once(embedded) -> None:
    app, client, team_id, h = embedded
    data = bytes(range(256)) * 9
    up = _upload(client, h, data)
    with ThreadPoolExecutor(8) as pool:
        codes = list(pool.map(lambda _: client.post(f"/v1/uploads/{up['id']}/commit",
                                                    headers=h).status_code, range(8)))
    with make_sessionmaker(app.state.engine)() as s:
        events = s.scalar(select(func.count()).select_from(AuditEvent).where(
            AuditEvent.action == "upload.commit", AuditEvent.target_id == up["id"]))
    print(f"8 parallel commits: codes {sorted(set(codes))}, {events} commit events")
    assert codes == [200] * 8, codes
    assert events == 1
