"""The embedded default: no servers at all (SQLite, a local folder store, the filesystem broker),
with the worker and beat child processes of :func:`pirqa.queue.start_embedded_workers`."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fixtures_services import wait_for, write_wall
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa.commands.worker import WORKER_APPS
from pirqa.config import Settings
from pirqa.db import Site, Structure, Team, Upload, init_db, make_engine, new_id
from pirqa.jobs import create_job, get_job, list_artifacts, mark_enqueued
from pirqa.storage import store_from_settings, upload_key

pytestmark = pytest.mark.integration


def test_embedded_workers_run_a_job_and_recover_a_lost_message(tmp_path: Path) -> None:
    settings = Settings.from_env({}, data_dir=tmp_path / "var", secret_key="embedded",
                                 heartbeat_interval_s=1, job_lost_after_s=3,
                                 reconcile_interval_s=1)
    assert settings.embedded_broker and settings.embedded_store
    init_db(settings.database_url)
    q.configure(settings)
    cloud = tmp_path / "wall.xyz"
    footprint = write_wall(cloud, length=3.0, height=1.2)
    store = store_from_settings(settings)
    engine = make_engine(settings.database_url)
    with Session(engine) as session:
        team = Team(name="embedded")
        session.add(team)
        session.flush()
        site = Site(team_id=team.id, name="s", crs="EPSG:32718", crs_wkt="")
        session.add(site)
        session.flush()
        structure = Structure(team_id=team.id, site_id=site.id, name="w", footprint=footprint)
        session.add(structure)
        uid = new_id()
        key = upload_key(team.id, uid, cloud.name)
        store.put_file(key, cloud)
        session.add(Upload(id=uid, team_id=team.id, filename=cloud.name, size_bytes=1,
                           sha256="0" * 64, part_size=1, state="committed", object_key=key))
        session.commit()
        jobs = [create_job(session, team_id=team.id, kind="project", structure_id=structure.id,
                           upload_id=uid).id for _ in range(2)]
        # the first is sent; the second's message is "lost" (never sent): beat must find it
        mark_enqueued(session, jobs[0], task_id=q.enqueue_job(jobs[0], "project"))
        mark_enqueued(session, jobs[1], task_id=q.new_task_id())

    workers = q.start_embedded_workers(settings, apps=WORKER_APPS)
    try:
        t0 = time.monotonic()

        def finished() -> bool:
            with Session(engine) as session:
                return all(get_job(session, j).state in ("succeeded", "failed") for j in jobs)

        wait_for(finished, timeout=120, interval=0.3, what="both embedded jobs")
        assert workers.alive()
        with Session(engine) as session:
            for job_id in jobs:
                job = get_job(session, job_id)
                assert job.state == "succeeded", job.error
                assert len(list_artifacts(session, job_id)) == 5
        assert time.monotonic() - t0 < 120
    finally:
        workers.stop(timeout=10)
        engine.dispose()
    assert not workers.alive() and all(p.poll() is not None for p in workers.procs)
    logs = sorted(p.name for p in (settings.data_dir / "logs").iterdir())
    assert logs == ["worker-inference.log", "worker-maintenance.log",
                    "worker-projection.log", "worker-training.log"]
