"""Retention on the embedded default (SQLite and the local-folder store)."""

from __future__ import annotations

import io
from datetime import timedelta

from sqlalchemy.orm import Session

from pirqa import jobs
from pirqa.db import Team, Upload, UploadPart, utcnow
from pirqa.retention import run_retention
from pirqa.storage import LocalStore, artifact_key, upload_key


def test_stale_uploads_orphans_and_multipart_on_the_local_store(sqlite_engine, tmp_path) -> None:
    store = LocalStore(tmp_path / "objects", secret_key="k")
    old = utcnow() - timedelta(days=10)
    with Session(sqlite_engine) as s:
        team = Team(name="t")
        s.add(team)
        s.flush()
        key = upload_key(team.id, "u1", "c.ply")
        mp = store.create_multipart(key)
        store.put_bytes("tmp-part", b"")  # not under teams/: never touched
        store.upload_part(key, mp, 1, io.BytesIO(b"abc"), 3)
        stale = Upload(id="u1", team_id=team.id, filename="c.ply", size_bytes=3, sha256="0" * 64,
                       part_size=3, state="created", object_key=key, multipart_id=mp,
                       created_at=old)
        s.add(stale)
        s.add(UploadPart(upload_id="u1", n=1, size_bytes=3, etag="e", received_at=old))
        lost = store.create_multipart(upload_key(team.id, "u2", "d.ply"))
        job = jobs.create_job(s, team_id=team.id, kind="project")
        kept = artifact_key(team.id, job.id, "mcop.npz")
        gone = artifact_key(team.id, "no-such-job", "mcop.npz")
        store.put_bytes(kept, b"1")
        store.put_bytes(gone, b"2")
        s.commit()
        team_id = team.id
        assert len(store.list_multipart(f"teams/{team_id}/")) == 2

        report = run_retention(s, store, upload_retention_s=7 * 86400,
                               now=utcnow() + timedelta(days=8))
        assert report.uploads_aborted == ["u1"]
        assert report.multipart_aborted == [upload_key(team_id, "u2", "d.ply")]
        assert report.objects_deleted == [gone]
        row = s.get(Upload, "u1")
        assert (row.state, row.multipart_id, row.parts) == ("aborted", None, [])
    assert store.list_multipart() == []
    assert [o.key for o in store.list("teams/")] == [kept]
    assert store.exists("tmp-part") and lost


def test_what_killed_writers_left_in_the_local_stores_tmp_is_swept(sqlite_engine,
                                                                   tmp_path) -> None:
    """A process killed in complete_multipart after its rename leaves ``tmp/done-<id>`` (the
    ended upload's parts), one killed while writing an object a half-written file; nothing
    swept either."""
    import os
    import time

    store = LocalStore(tmp_path / "objects", secret_key="k")
    tmp = store.root / "tmp"
    (tmp / ("done-" + "a" * 32)).mkdir()
    (tmp / ("done-" + "a" * 32) / "00001").write_bytes(b"part")
    half_old, half_new = tmp / "tmpold", tmp / "tmpnew"
    half_old.write_bytes(b"half")
    half_new.write_bytes(b"being written")
    two_hours_ago = time.time() - 7200
    os.utime(half_old, (two_hours_ago, two_hours_ago))
    with Session(sqlite_engine) as s:
        report = run_retention(s, store, upload_retention_s=7 * 86400)
    assert report.tmp_removed == ["done-" + "a" * 32, "tmpold"]
    assert sorted(p.name for p in tmp.iterdir()) == ["tmpnew"]  # a live writer's file stays
