"""A kill -9 of the training worker's main process under the embedded stack (SQLite, a local
folder store, the filesystem broker, :func:`pirqa.queue.start_embedded_workers`): restarted by
the supervisor, the job is sent again by the beat's reconciler, resumes from its checkpoint,
finishes once, and its model version ends in a final state."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from fixtures_services import wait_for, write_wall
from sqlalchemy import select
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa import versions
from pirqa.commands.worker import WORKER_APPS
from pirqa.config import Settings
from pirqa.db import ModelVersion, Site, Structure, Team, Upload, init_db, make_engine, new_id
from pirqa.jobs import create_job, get_job, mark_enqueued
from pirqa.storage import store_from_settings, upload_key

pytestmark = pytest.mark.integration

TRAIN = {"generator": "tiny", "method": "ours", "discriminator": "patch", "use_sim": False,
         "disc_ndf": 16, "crop_width": 64, "batch_size": 2, "held_out": 0.5, "steps": 12,
         "checkpoint_every": 2, "init_from": "none", "seed": 1}
PROJECTION = {"height_px": 64, "pixel_size": 0.04, "guide_height": 1.0}


def _send(session: Session, **kw) -> str:
    job = create_job(session, **kw)
    mark_enqueued(session, job.id, task_id=q.enqueue_job(job.id, kw["kind"]))
    return job.id


def _embedded_team(tmp_path: Path, **overrides) -> tuple[Settings, object, object, str,
                                                        list[str]]:
    """Embedded settings, store and engine; a team whose two walls' projections are sent."""
    settings = Settings.from_env({}, data_dir=tmp_path / "var", secret_key="embedded",
                                 heartbeat_interval_s=1, job_lost_after_s=5,
                                 reconcile_interval_s=1, **overrides)
    init_db(settings.database_url)
    q.configure(settings)
    store = store_from_settings(settings)
    engine = make_engine(settings.database_url)
    with Session(engine) as session:
        team = Team(name="embedded-train")
        session.add(team)
        session.flush()
        site = Site(team_id=team.id, name="s", crs="EPSG:32718", crs_wkt="")
        session.add(site)
        session.flush()
        projections = []
        for k in range(2):
            cloud = tmp_path / f"wall{k}.ply"
            footprint = write_wall(cloud, length=4.0 + k, height=1.0, step=0.04, seed=k,
                                   origin=(500000.0 + 20 * k, 8600000.0, 3200.0))
            structure = Structure(team_id=team.id, site_id=site.id, name=f"w{k}",
                                  footprint=footprint)
            session.add(structure)
            uid = new_id()
            key = upload_key(team.id, uid, cloud.name)
            store.put_file(key, cloud)
            session.add(Upload(id=uid, team_id=team.id, filename=cloud.name, size_bytes=1,
                               sha256="0" * 64, part_size=1, state="committed", object_key=key))
            session.commit()
            projections.append(_send(session, team_id=team.id, kind="project",
                                     structure_id=structure.id, upload_id=uid,
                                     params=PROJECTION))
        team_id = team.id
    return settings, store, engine, team_id, projections


def _projected(engine, projections: list[str]):
    """Wait for the projections to succeed; return the job-state lookup."""
    def state(job_id: str) -> str:
        with Session(engine) as session:
            return get_job(session, job_id).state

    wait_for(lambda: all(state(j) in ("succeeded", "failed") for j in projections),
             timeout=180, interval=0.3, what="the embedded projections")
    assert [state(j) for j in projections] == ["succeeded", "succeeded"]
    return state


def test_embedded_training_worker_killed_resumes_and_its_version_ends(tmp_path: Path) -> None:
    from pirqa.train import read_checkpoint

    settings, store, engine, team_id, projections = _embedded_team(tmp_path)
    workers = q.start_embedded_workers(settings, apps=WORKER_APPS)
    try:
        state = _projected(engine, projections)
        with Session(engine) as session:
            job_id = _send(session, team_id=team_id, kind="train", params=TRAIN)

        def checkpointed() -> int:
            with Session(engine) as session:
                row = versions.for_job(session, job_id)
            if row is None or not store.exists(f"teams/{team_id}/models/{row.id}/last.pt"):
                return 0
            data = store.get_bytes(f"teams/{team_id}/models/{row.id}/last.pt")
            return int(read_checkpoint(data)["step"])

        step = wait_for(checkpointed, timeout=300, interval=0.2, what="the first checkpoint")
        training = workers.procs[2]  # projection, inference, training, maintenance
        os.kill(training.pid, signal.SIGKILL)  # the worker's main process
        assert 0 < step < TRAIN["steps"]
        wait_for(lambda: workers.procs[2].pid != training.pid, timeout=60, interval=0.2,
                 what="the supervisor to restart the training worker")
        wait_for(lambda: state(job_id) in ("succeeded", "failed", "cancelled"), timeout=480,
                 interval=0.5, what="the resumed training")
        assert workers.alive()
    finally:
        workers.stop(timeout=10)
    with Session(engine) as session:
        job = get_job(session, job_id)
        assert job.state == "succeeded", job.error
        assert job.attempts == 2
        rows = session.scalars(select(ModelVersion).where(ModelVersion.job_id == job_id)).all()
    engine.dispose()
    assert len(rows) == 1  # one version across both attempts
    version = rows[0]
    training_metrics = version.metrics["training"]
    assert training_metrics["resumed_from"] >= step and training_metrics["steps"] == 12
    assert version.state in versions.FINAL
    assert version.state == ("active" if version.metrics["gate"]["promote"] else "rejected")


def test_embedded_trainer_runs_a_job_on_two_gloo_ranks_through_torchrun(tmp_path: Path) -> None:
    """``PIRQA_TRAIN_PROCESSES=2`` on a CPU trainer: the ``train`` job runs torchrun with two
    gloo ranks (DDP), rank 0's checkpoints reach the store, the gate judges the result."""
    from pirqa.train import read_checkpoint

    settings, store, engine, team_id, projections = _embedded_team(
        tmp_path, train_processes=2, train_device="cpu")
    workers = q.start_embedded_workers(settings, apps=WORKER_APPS)
    try:
        state = _projected(engine, projections)
        with Session(engine) as session:
            job_id = _send(session, team_id=team_id, kind="train",
                           params={**TRAIN, "steps": 4, "checkpoint_every": 2})
        wait_for(lambda: state(job_id) in ("succeeded", "failed", "cancelled"), timeout=480,
                 interval=0.5, what="the distributed training")
    finally:
        workers.stop(timeout=10)
    with Session(engine) as session:
        job = get_job(session, job_id)
        assert job.state == "succeeded", job.error
        version = versions.for_job(session, job_id)
    engine.dispose()
    assert version.metrics["training"]["processes"] == 2
    assert version.metrics["training"]["steps"] == 4
    last = read_checkpoint(store.get_bytes(f"teams/{team_id}/models/{version.id}/last.pt"))
    assert last["world_size"] == 2 and last["step"] == 4  # two ranks trained it, rank 0 wrote
    assert version.checkpoint_key == f"teams/{team_id}/models/{version.id}/generator.pt"
    assert version.state in versions.FINAL and version.metrics["gate"]["n_windows"] >= 16
