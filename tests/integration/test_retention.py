"""Retention and deletion on the real S3 server (SeaweedFS) and PostgreSQL: stale uploads and
their parts are aborted, deleting a site or structure leaves no object of theirs behind, and
objects no row refers to are swept."""

from __future__ import annotations

from datetime import timedelta

import pytest
from api_helpers import WALL_FOOTPRINT, make_app, sha256_hex, upload_bytes
from fastapi.testclient import TestClient
from fixtures_services import create_database, drop_database
from sqlalchemy import select, update

from pirqa import jobs
from pirqa.db import (
    Artifact,
    AuditEvent,
    Job,
    Upload,
    init_db,
    make_engine,
    make_sessionmaker,
    utcnow,
)
from pirqa.retention import RETENTION_TASK, retention_task, run_retention
from pirqa.storage import S3Store, artifact_key, team_prefix

pytestmark = pytest.mark.integration

DAY = 24 * 3600


@pytest.fixture(scope="module")
def s3_store(seaweed):
    return S3Store(endpoint=seaweed.endpoint, access_key=seaweed.access_key,
                   secret_key=seaweed.secret_key, bucket="pirqa-retention", secure=False)


@pytest.fixture(scope="module")
def ret_url():
    """A database of this module's own: retention sweeps every team, so no other test's
    uploads may be in reach (nor be aborted by these tests)."""
    url = create_database("pirqa_retention")
    try:
        init_db(url)
        yield url
    finally:
        drop_database(url)


@pytest.fixture(scope="module")
def ret_engine(ret_url):
    engine = make_engine(ret_url)
    yield engine
    engine.dispose()


@pytest.fixture(scope="module")
def s3_client(api_settings, s3_store, ret_url, ret_engine):
    app = make_app(api_settings.replace(database_url=ret_url), s3_store, ret_engine)
    with TestClient(app) as c:
        yield c


@pytest.fixture
def factory(ret_engine):
    return make_sessionmaker(ret_engine)


@pytest.fixture
def team(make_team, ret_url):
    return make_team(roles=("member",), url=ret_url)


def _referenced(session, team_id: str) -> set[str]:
    """Every object key a row of the team refers to."""
    keys = set(session.scalars(select(Upload.object_key).where(
        Upload.team_id == team_id, Upload.state == "committed")))
    return keys | set(session.scalars(select(Artifact.object_key).where(
        Artifact.team_id == team_id)))


def _job_with_artifacts(client, factory, store, team, structure_id, upload_id,
                        names=("mcop.npz", "preview-color.png")) -> str:
    """Submit a job and store artifacts for it as its worker would."""
    job = client.post("/v1/jobs", headers=team.auth(), json={
        "kind": "project", "structure_id": structure_id, "upload_id": upload_id}).json()
    with factory() as s:
        for name in names:
            key = artifact_key(team.id, job["id"], name)
            store.put_bytes(key, name.encode() * 10)
            jobs.put_artifact(s, job_id=job["id"], name=name, key=key,
                              content_type="application/octet-stream", size_bytes=len(name) * 10)
    return job["id"]


def test_deleting_a_site_or_structure_leaves_no_orphaned_objects(s3_client, s3_store, factory,
                                                                 team) -> None:
    h = team.auth()
    prefix = team_prefix(team.id)
    up = upload_bytes(s3_client, h, b"ply\nformat ascii 1.0\n" * 40)
    site = s3_client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"}).json()
    structures = [s3_client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                                 json={"name": f"w{i}", "footprint": WALL_FOOTPRINT}).json()
                  for i in range(2)]
    job_ids = [_job_with_artifacts(s3_client, factory, s3_store, team, st["id"], up["id"])
               for st in structures for _ in range(2)]
    assert len(s3_store.list(prefix)) == 1 + 2 * len(job_ids)

    # a structure: its two jobs and their four objects go, the rest stays
    r = s3_client.delete(f"/v1/structures/{structures[0]['id']}", headers=h)
    assert r.status_code == 204
    with factory() as s:
        assert {o.key for o in s3_store.list(prefix)} == _referenced(s, team.id)
        assert s.scalar(select(Job.id).where(Job.id.in_(job_ids[:2]))) is None
        assert len(s.scalars(select(Job).where(Job.id.in_(job_ids[2:]))).all()) == 2
    assert len(s3_store.list(prefix)) == 1 + 4

    # the site: its other structure, jobs and objects go; the team's upload stays usable
    r = s3_client.delete(f"/v1/sites/{site['id']}", headers=h)
    assert r.status_code == 204
    with factory() as s:
        left = {o.key for o in s3_store.list(prefix)}
        assert left == _referenced(s, team.id) == {s.get(Upload, up["id"]).object_key}
        event = s.scalars(select(AuditEvent).where(AuditEvent.action == "site.delete",
                                                   AuditEvent.target_id == site["id"])).one()
        assert event.details["objects"] == 4 and event.details["jobs"] == 2
    assert s3_client.get(f"/v1/structures/{structures[1]['id']}", headers=h).status_code == 404
    # and deleting the upload empties the team's prefix
    assert s3_client.delete(f"/v1/uploads/{up['id']}", headers=h).status_code == 204
    assert s3_store.list(prefix) == []
    assert s3_store.list_multipart(prefix) == []


def test_stale_uploads_and_their_parts_are_aborted(s3_client, s3_store, factory,
                                                   team) -> None:
    h = team.auth()
    prefix = team_prefix(team.id)
    data = bytes(range(256)) * 40
    stale = s3_client.post("/v1/uploads", headers=h, json={
        "filename": "stale.laz", "size_bytes": len(data), "sha256": sha256_hex(data)}).json()
    assert s3_client.put(f"/v1/uploads/{stale['id']}/parts/1", headers=h,
                         content=data).status_code == 200
    fresh = s3_client.post("/v1/uploads", headers=h, json={
        "filename": "fresh.laz", "size_bytes": len(data), "sha256": sha256_hex(data)}).json()
    done = upload_bytes(s3_client, h, data, filename="done.laz")
    # an upload the API started in the store but never recorded (it stopped in between)
    lost_key = f"{prefix}uploads/never-recorded/cloud.laz"
    lost_id = s3_store.create_multipart(lost_key)
    assert {m.key for m in s3_store.list_multipart(prefix)} == {
        stale_key := _key(factory, stale["id"]), _key(factory, fresh["id"]), lost_key}

    with factory() as s:
        s.execute(update(Upload).where(Upload.id == stale["id"])
                  .values(created_at=utcnow() - timedelta(days=8)))
        s.commit()
        # a week's retention, run a day after the S3 uploads began: only the old row is stale
        report = run_retention(s, s3_store, upload_retention_s=7 * DAY)
        assert report.uploads_aborted == [stale["id"]]
        assert report.multipart_aborted == []
        # eight days on, the fresh upload is stale too, and so is the never-recorded one
        later = utcnow() + timedelta(days=8)
        report = run_retention(s, s3_store, upload_retention_s=7 * DAY, now=later)
        assert report.multipart_aborted == [lost_key]
        assert set(report.uploads_aborted) == {fresh["id"]}
    r = s3_client.get(f"/v1/uploads/{stale['id']}", headers=h).json()
    assert (r["state"], r["parts_received"]) == ("aborted", [])
    assert s3_store.list_multipart(prefix) == []
    assert {o.key for o in s3_store.list(prefix)} == {_key(factory, done["id"])}
    assert stale_key not in {o.key for o in s3_store.list(prefix)}
    # an aborted upload no longer counts against the quota, and cannot be committed
    usage = s3_client.get("/v1/usage", headers=h).json()
    assert usage["upload_bytes"] == len(data)
    assert s3_client.post(f"/v1/uploads/{stale['id']}/commit", headers=h).status_code == 409
    with factory() as s:
        expired = s.scalars(select(AuditEvent).where(
            AuditEvent.team_id == team.id, AuditEvent.action == "upload.expire")).all()
        assert {e.target_id for e in expired} == {stale["id"], fresh["id"]}
        assert all(e.actor == "retention" for e in expired)
    assert lost_id


def _key(factory, upload_id: str) -> str:
    with factory() as s:
        return s.get(Upload, upload_id).object_key


def test_objects_without_rows_are_swept(s3_store, factory, team) -> None:
    prefix = team_prefix(team.id)
    with factory() as s:
        job = jobs.create_job(s, team_id=team.id, kind="project")
    kept = artifact_key(team.id, job.id, "mcop.npz")
    orphan = artifact_key(team.id, "00000000-dead-job0-0000-000000000000", "mcop.npz")
    orphan_upload = f"{prefix}uploads/00000000-dead-upl0-0000-000000000000/cloud.ply"
    for key in (kept, orphan, orphan_upload):
        s3_store.put_bytes(key, b"x")
    with factory() as s:
        # within the grace period nothing is touched (its row may be on its way)
        assert run_retention(s, s3_store, upload_retention_s=DAY).objects_deleted == []
        report = run_retention(s, s3_store, upload_retention_s=DAY,
                               now=utcnow() + timedelta(hours=2))
    assert sorted(report.objects_deleted) == sorted([orphan, orphan_upload])
    assert [o.key for o in s3_store.list(prefix)] == [kept]


def test_retention_is_a_maintenance_task() -> None:
    from pirqa import queue

    assert retention_task is not None and retention_task.name == RETENTION_TASK
    assert RETENTION_TASK in queue.app.tasks
    routes = queue.celery_config(queue.current_settings())["task_routes"]
    assert routes["pirqa.maintenance.*"] == {"queue": "maintenance"}
