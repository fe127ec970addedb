"""Outages on the real services, survived with nothing lost (marked ``outage``: they run last,
one at a time, under /tmp/pirqa-outage.lock).

* the S3 server (a SeaweedFS of this module's own) stopped while a ``project`` job runs, then
  started again: the task retries with back-off and the job succeeds, artifacts complete;
* the machine's PostgreSQL restarted while a job runs: the worker reconnects and the job
  succeeds (this one breaks every other client of that PostgreSQL for a second or two);
* a job whose task kills its worker process every time (``tests/integration/crash_tasks.py``,
  loaded only into this module's worker) is failed after its attempt limit with the reason
  recorded, and the job queued behind it still succeeds.

Not covered here: a worker killed during *training* resuming from its checkpoint (the trainer's
own tests hold that case).
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import pytest
from fixtures_services import (
    REPO,
    Proc,
    Stack,
    create_database,
    drop_database,
    lock_redis_db,
    run_env,
    seed_projection_input,
    unlock_redis_db,
    wait_for,
    write_wall,
)
from outage_helpers import RestartableSeaweed, outage_lock, pg_started_at, restart_postgres
from sqlalchemy import select
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa.commands.worker import WORKER_APPS
from pirqa.db import Artifact, Job, init_db, make_engine
from pirqa.jobs import create_job, get_job, mark_enqueued

pytestmark = [pytest.mark.integration, pytest.mark.outage]

ARTIFACTS = 5  # mcop.npz and four previews


@pytest.fixture(scope="module")
def outage_stack(tmp_path_factory: pytest.TempPathFactory):
    """Its own S3 server, database, Redis database, projection worker and beat."""
    root = tmp_path_factory.mktemp("outage")
    weed = RestartableSeaweed(root / "seaweed")
    weed.start()
    database_url = create_database("pirqa_outage")
    token = uuid.uuid4().hex
    redis_n = lock_redis_db(token)
    broker = f"redis://127.0.0.1:6379/{redis_n}"
    stack = Stack(root=root, env=run_env(root, weed.server, database_url, broker),
                  s3=weed.server, database_url=database_url, broker_url=broker)
    try:
        init_db(database_url)
        stack.workers(["projection", "maintenance"])
        q.configure(stack.settings())
        yield stack, weed
    finally:
        stack.stop_all()
        weed.stop()
        drop_database(database_url)
        unlock_redis_db(redis_n, token)


@pytest.fixture(scope="module")
def engine(outage_stack):
    stack, _ = outage_stack
    eng = make_engine(stack.database_url)
    yield eng
    eng.dispose()


@pytest.fixture(scope="module")
def long_wall(outage_stack, tmp_path_factory):
    """A wall big enough that its job runs for seconds (the fault lands mid-job)."""
    stack, _ = outage_stack
    path = tmp_path_factory.mktemp("walls") / "long-wall.ply"
    footprint = write_wall(path, length=30.0, height=2.0, step=0.015)
    return seed_projection_input(stack, path, footprint)


def submit(engine, seeded, *, max_attempts: int = 3, task: str | None = None) -> str:
    """Create a projection job and send it, as the API does (or to another task)."""
    with Session(engine) as session:
        job = create_job(session, team_id=seeded.team_id, kind="project",
                         structure_id=seeded.structure_id, upload_id=seeded.upload_id,
                         max_attempts=max_attempts)
        if task is None:
            task_id = q.enqueue_job(job.id, "project")
        else:
            task_id = q.new_task_id()
            q.app.send_task(task, args=[job.id], task_id=task_id)
        mark_enqueued(session, job.id, task_id=task_id)
        return job.id


def job_row(engine, job_id: str) -> Job:
    with Session(engine, expire_on_commit=False) as session:
        job = get_job(session, job_id)
        session.expunge(job)
        return job


def wait_state(engine, job_id: str, states: tuple[str, ...], timeout: float) -> Job:
    return wait_for(lambda: (j := job_row(engine, job_id)).state in states and j,
                    timeout=timeout, interval=0.05, what=f"job {job_id} to be {states}")


def assert_artifacts_complete(stack: Stack, engine, job: Job) -> None:
    from pirqa.storage import store_from_settings

    with Session(engine) as session:
        arts = session.scalars(select(Artifact).where(Artifact.job_id == job.id)).all()
        keys = sorted(a.object_key for a in arts)
    assert len(arts) == ARTIFACTS and len({a.name for a in arts}) == ARTIFACTS
    stored = sorted(o.key for o in store_from_settings(stack.settings()).list(
        f"teams/{job.team_id}/jobs/{job.id}/"))
    assert stored == keys  # every artifact stored once, nothing left over


def log_since(proc: Proc, start: int) -> str:
    with open(proc.log, "rb") as f:
        f.seek(start)
        return f.read().decode(errors="replace")


def test_s3_down_during_a_job_is_retried_with_backoff(outage_stack, engine, long_wall) -> None:
    stack, weed = outage_stack
    start = stack.log_size("projection")
    job_id = submit(engine, long_wall, max_attempts=10)
    wait_state(engine, job_id, ("running",), timeout=60)
    with outage_lock():
        weed.stop()  # the job is mid-way: its next store access fails
        try:
            failed_over = wait_for(
                lambda: "transient fault" in log_since(stack.procs["projection"], start),
                timeout=90, interval=0.2, what="the task to meet the S3 outage")
            assert job_row(engine, job_id).state in ("queued", "running")
            time.sleep(2)  # down a while longer: a retry or two meet it too
        finally:
            weed.start()
    job = wait_state(engine, job_id, ("succeeded", "failed"), timeout=240)
    assert job.state == "succeeded", job.error
    assert failed_over and job.attempts >= 2
    log = log_since(stack.procs["projection"], start)
    delays = [float(part.split(" s")[0]) for part in log.split("; retry in ")[1:]]
    assert delays and all(0.4 < d <= 300 for d in delays)
    assert_artifacts_complete(stack, engine, job)


def test_postgres_restart_during_a_job_the_worker_reconnects(outage_stack, engine,
                                                             long_wall) -> None:
    stack, _ = outage_stack
    job_id = submit(engine, long_wall, max_attempts=10)
    wait_state(engine, job_id, ("running",), timeout=60)
    before = pg_started_at()
    with outage_lock():
        restart_postgres(down_s=1.5)
    assert pg_started_at() != before  # it really went down: every connection was cut
    engine.dispose()  # ours were cut too
    job = wait_state(engine, job_id, ("succeeded", "failed"), timeout=240)
    assert job.state == "succeeded", job.error
    assert_artifacts_complete(stack, engine, job)
    # the worker and beat are the same processes: they reconnected, nothing restarted them
    assert stack.procs["projection"].alive() and stack.procs["maintenance"].alive()


def test_a_job_that_always_crashes_its_worker_fails_and_does_not_block_the_queue(
        outage_stack, engine, tmp_path: Path) -> None:
    stack, _ = outage_stack
    # without beat, only the broker's redelivery brings the crashed job back (the reconciler
    # would resend it to the real projector, which is not what this test is about)
    stack.procs["maintenance"].stop()
    old = stack.procs["projection"]
    old.stop()
    env = {**stack.env, "PYTHONPATH": str(REPO / "tests" / "integration")}
    argv = q.worker_argv(["projection"], app=WORKER_APPS["projection"],
                         hostname=f"crash-{uuid.uuid4().hex[:6]}@test", include=("crash_tasks",))
    worker = Proc("projection", argv, stack.root / "crash-worker.log").start(env)
    stack.procs["projection"] = worker
    try:
        wait_for(lambda: b" ready." in worker.log.read_bytes(), timeout=90,
                 what="the crash worker to start")
        path = tmp_path / "wall.ply"
        seeded = seed_projection_input(stack, path, write_wall(path, length=4.0))
        crasher = submit(engine, seeded, max_attempts=3, task="pirqa.projection.crash_always")
        behind = submit(engine, seeded)
        job = wait_state(engine, crasher, ("failed", "succeeded"), timeout=180)
        assert job.state == "failed"
        assert job.attempts == 3
        assert "maximum number of times" in job.error and "crashed" in job.error
        nxt = wait_state(engine, behind, ("succeeded", "failed"), timeout=120)
        assert nxt.state == "succeeded", nxt.error
        assert_artifacts_complete(stack, engine, nxt)
        log = worker.log.read_text(errors="replace")
        assert log.count("exitcode 70") >= 3, log[-3000:]  # it really died, three times
    finally:
        worker.stop()
        stack.workers(["projection", "maintenance"])
