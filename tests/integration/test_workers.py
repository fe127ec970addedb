"""Celery workers against the real services: routing, projection, faults, metrics.

The jobs here are submitted the way the API submits them (``create_job`` + ``enqueue_job`` +
``mark_enqueued``) so that each fault test can reach into the processes it breaks; the HTTP
path end to end is in ``test_e2e_http.py``.
"""

from __future__ import annotations

import io
import time
import urllib.request
from pathlib import Path

import pytest
from fixtures_services import (
    Proc,
    Seeded,
    Stack,
    children,
    restart_redis,
    seed_projection_input,
    stopped,
    wait_for,
    write_wall,
)
from sqlalchemy import select
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa import faults
from pirqa.db import Artifact, Job, make_engine
from pirqa.jobs import create_job, get_job, mark_enqueued

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def engine(stack: Stack):
    q.configure(stack.settings())
    eng = make_engine(stack.database_url)
    yield eng
    eng.dispose()


@pytest.fixture(scope="module")
def wall_input(stack: Stack, tmp_path_factory: pytest.TempPathFactory) -> Seeded:
    path = tmp_path_factory.mktemp("walls") / "wall.ply"
    footprint = write_wall(path, length=4.0, height=1.5)
    return seed_projection_input(stack, path, footprint)


def submit(engine, seeded: Seeded, *, params: dict | None = None) -> str:
    """Create a projection job and send it, as the API does."""
    with Session(engine) as session:
        job = create_job(session, team_id=seeded.team_id, kind="project",
                         structure_id=seeded.structure_id, upload_id=seeded.upload_id,
                         params=params or {})
        job_id = job.id
        task_id = q.enqueue_job(job_id, "project")
        mark_enqueued(session, job_id, task_id=task_id)
    return job_id


def job_row(engine, job_id: str) -> Job:
    with Session(engine, expire_on_commit=False) as session:
        job = get_job(session, job_id)
        assert job is not None
        session.expunge(job)
        return job


def wait_finished(engine, job_id: str, timeout: float = 90.0) -> Job:
    return wait_for(lambda: (j := job_row(engine, job_id)).state in
                    ("succeeded", "failed", "cancelled") and j,
                    timeout=timeout, interval=0.2, what=f"job {job_id} to finish")


def artifacts(engine, job_id: str) -> list[Artifact]:
    with Session(engine) as session:
        rows = session.scalars(select(Artifact).where(Artifact.job_id == job_id)).all()
        for row in rows:
            session.expunge(row)
        return list(rows)


def test_ping_is_routed_to_each_queue(stack: Stack, engine) -> None:
    for queue in q.ALL_QUEUES:
        result = q.app.send_task(q.PING_TASKS[queue]).get(timeout=30)
        assert result["queue"] == queue
        assert result["routing_key"] == queue
        # the worker that answered consumes exactly that queue
        assert result["hostname"].startswith(f"{queue}-") or queue == "maintenance"
    # GPU workers have not imported torch in their pool child just by starting (restart the
    # worker first: an earlier test of the session may have run a model job on it)
    stack.worker("inference")
    assert q.app.send_task(q.PING_TASKS["inference"]).get(timeout=30)["torch_loaded"] is False


def _maps(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


def test_gpu_workers_initialise_torch_only_in_the_pool_child(stack: Stack, engine) -> None:
    for queue, task in (("inference", "pirqa.inference.device"),
                        ("training", "pirqa.training.device")):
        info = q.app.send_task(task).get(timeout=60)
        assert info["device"] in ("cpu", "cuda:0")
        parent = stack.procs[queue].proc.pid
        assert info["pid"] != parent  # the task ran in the forked pool child ...
        assert "libtorch" in _maps(info["pid"])  # ... which loaded torch on first use
        assert "libtorch" not in _maps(parent)  # the parent that forks never did
        # the next task in the same child finds torch already there (loaded once)
        again = q.app.send_task(q.PING_TASKS[queue]).get(timeout=30)
        assert again["pid"] == info["pid"] and again["torch_loaded"] is True


def test_projection_job_succeeds_and_outputs_parse(stack: Stack, engine,
                                                   wall_input: Seeded) -> None:
    from pirqa.mcop import load_mcop
    from pirqa.storage import store_from_settings

    job_id = submit(engine, wall_input)
    job = wait_finished(engine, job_id)
    assert job.state == "succeeded", job.error
    assert job.progress == 1.0 and job.attempts == 1
    names = sorted(a.name for a in artifacts(engine, job_id))
    assert names == ["mcop.npz", "preview-color.png", "preview-depth.png", "preview-mask.png",
                     "preview-rotation.png"]
    store = store_from_settings(stack.settings())
    image = load_mcop(io.BytesIO(store.get_bytes(f"teams/{wall_input.team_id}/jobs/{job_id}/"
                                                 "mcop.npz")))
    assert image.mask.any() and image.height in (256, 384)
    from PIL import Image

    png = Image.open(io.BytesIO(store.get_bytes(
        f"teams/{wall_input.team_id}/jobs/{job_id}/preview-color.png")))
    assert png.size == (image.width, image.height)


def test_duplicate_message_of_finished_job_does_nothing(stack: Stack, engine,
                                                        wall_input: Seeded) -> None:
    job_id = submit(engine, wall_input)
    first = wait_finished(engine, job_id)
    assert first.state == "succeeded"
    before = {a.name: a.created_at for a in artifacts(engine, job_id)}
    # a second delivery (a broker redelivery, a reconciler resend) of the same job
    result = q.app.send_task("pirqa.projection.project", args=[job_id])
    time.sleep(3)
    again = job_row(engine, job_id)
    assert again.attempts == 1 and again.state == "succeeded"
    assert {a.name: a.created_at for a in artifacts(engine, job_id)} == before
    assert result.id  # it was sent


def test_corrupt_cloud_fails_with_actionable_error(stack: Stack, engine, wall_input: Seeded,
                                                   tmp_path: Path) -> None:
    bad = tmp_path / "broken.ply"
    good = Path(tmp_path / "ok.ply")
    footprint = write_wall(good)
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 3])  # truncated mid-body
    seeded = seed_projection_input(stack, bad, footprint)
    bad_id = submit(engine, seeded)
    ok_id = submit(engine, wall_input)
    failed = wait_finished(engine, bad_id)
    assert failed.state == "failed"
    assert failed.attempts == 1  # bad input is not retried
    assert "broken.ply" in failed.error and "/tmp" not in failed.error
    assert artifacts(engine, bad_id) == []
    # the other job, submitted after it, is unaffected
    assert wait_finished(engine, ok_id).state == "succeeded"


def test_bad_params_fail_the_job_naming_the_parameter(stack: Stack, engine,
                                                      wall_input: Seeded) -> None:
    job = wait_finished(engine, submit(engine, wall_input, params={"pixel_size": 7}))
    assert job.state == "failed" and "params.pixel_size" in job.error and job.attempts == 1


def test_worker_killed_mid_job_job_still_succeeds_once(stack: Stack, engine,
                                                       tmp_path: Path) -> None:
    from pirqa.storage import store_from_settings

    # a bigger wall, so that the job is still running when the worker dies
    path = tmp_path / "long-wall.ply"
    footprint = write_wall(path, length=30.0, height=2.0, step=0.015)
    seeded = seed_projection_input(stack, path, footprint)
    job_id = submit(engine, seeded)
    wait_for(lambda: job_row(engine, job_id).state == "running", timeout=60, interval=0.02,
             what="the job to start")
    stack.procs["projection"].kill9()
    assert job_row(engine, job_id).state == "running"  # died mid-job
    stack.worker("projection")  # a worker is back; the reconciler resends the lost job
    job = wait_finished(engine, job_id, timeout=120)
    assert job.state == "succeeded", job.error
    assert job.attempts == 2
    arts = artifacts(engine, job_id)
    assert len(arts) == 5 and len({a.name for a in arts}) == 5
    keys = [o.key for o in store_from_settings(stack.settings()).list(
        f"teams/{seeded.team_id}/jobs/{job_id}/")]
    assert sorted(keys) == sorted(a.object_key for a in arts)  # nothing left over, no doubles


@pytest.mark.parametrize("step", faults.JOB_STEPS)
def test_worker_killed_at_a_step_of_a_jobs_end_loses_and_doubles_nothing(
        stack: Stack, engine, wall_input: Seeded, step: str) -> None:
    """A projection worker (and its pool) killed with -9 exactly at a step of a job's end
    (``PIRQA_TEST_STOP_AT``: the pool child stops itself there): an artifact stored but not
    recorded, every artifact recorded but the job not marked, the job marked but its message
    not acknowledged. The job ends succeeded, each artifact once, nothing stray under it."""
    from pirqa.storage import store_from_settings

    stack.procs["projection"].stop()
    argv = [*stack.procs["projection"].argv]
    doomed = Proc("projection-doomed", argv, stack.root / "projection-doomed.log")
    start = stack.log_size("projection-doomed")
    doomed.start({**stack.env, faults.STOP_AT_ENV: step})
    try:
        wait_for(lambda: b" ready." in doomed.log.read_bytes()[start:], timeout=90,
                 interval=0.2, what="the doomed worker to start")
        job_id = submit(engine, wall_input)
        wait_for(lambda: any(stopped(c) for c in children(doomed.proc.pid)), timeout=120,
                 interval=0.05, what=f"the pool child to stop at {step}")
        doomed.kill9()
    finally:
        doomed.stop()
        stack.worker("projection")  # a worker is back; the reconciler resends a lost job
    job = wait_finished(engine, job_id, timeout=120)
    assert job.state == "succeeded", job.error
    # marked succeeded before the kill: never run again; else resent and run once more
    assert job.attempts == (1 if step == faults.JOB_SUCCEEDED else 2)
    arts = artifacts(engine, job_id)
    assert len(arts) == 5 and len({a.name for a in arts}) == 5
    keys = [o.key for o in store_from_settings(stack.settings()).list(
        f"teams/{wall_input.team_id}/jobs/{job_id}/")]
    assert sorted(keys) == sorted(a.object_key for a in arts)


def test_cancel_while_running_stops_the_job(stack: Stack, engine, tmp_path: Path) -> None:
    from pirqa.jobs import cancel

    path = tmp_path / "long-wall.ply"
    footprint = write_wall(path, length=30.0, height=2.0, step=0.015)
    job_id = submit(engine, seed_projection_input(stack, path, footprint))
    wait_for(lambda: job_row(engine, job_id).state == "running", timeout=60, interval=0.02,
             what="the job to start")
    with Session(engine) as session:
        cancel(session, job_id)
    # the worker notices (heartbeat or next stage), stops, and takes the next job
    log = stack.procs["projection"].log
    wait_for(lambda: any(job_id in line and "'outcome': 'cancelled'" in line
                         for line in log.read_text(errors="replace").splitlines()),
             timeout=60, interval=0.2, what="the worker to stop the cancelled job")
    job = job_row(engine, job_id)
    assert job.state == "cancelled" and job.progress < 1.0 and job.attempts == 1


@pytest.mark.outage  # it restarts the machine's Redis, which every test run shares
def test_redis_restart_with_queued_jobs_loses_none(stack: Stack, engine,
                                                   wall_input: Seeded) -> None:
    from outage_helpers import outage_lock

    # hold the queue: no projection worker while the jobs wait and Redis restarts
    stack.procs["projection"].stop()
    job_ids = [submit(engine, wall_input) for _ in range(3)]
    assert q.queue_depths(stack.settings())["projection"] >= 3
    with outage_lock():  # never while another run's outage test breaks a service
        restart_redis(down_s=0.5)  # Redis keeps nothing on disk: the queue is gone
    assert q.queue_depths(stack.settings())["projection"] == 0
    stack.worker("projection")
    finished = [wait_finished(engine, job_id, timeout=120) for job_id in job_ids]
    assert [j.state for j in finished] == ["succeeded"] * 3, [j.error for j in finished]
    assert all(j.attempts == 1 for j in finished)
    # the beat process counted what it resent
    from pirqa.metrics import parse_exposition

    text = urllib.request.urlopen(f"http://127.0.0.1:{stack.metrics_ports['maintenance']}"
                                  "/metrics", timeout=10).read().decode()
    actions = {lab["action"]: v for lab, v in
               parse_exposition(text)["pirqa_reconciler_actions_total"]}
    assert actions["requeued"] >= 3


def test_worker_serves_job_metrics(stack: Stack, engine, wall_input: Seeded) -> None:
    from pirqa.metrics import parse_exposition

    port = stack.metrics_ports["projection"]
    job_id = submit(engine, wall_input)
    assert wait_finished(engine, job_id).state == "succeeded"
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    samples = parse_exposition(text)
    finished = {tuple(sorted(lab.items())): v for lab, v in samples["pirqa_jobs_finished_total"]}
    assert finished[(("kind", "project"), ("status", "succeeded"))] >= 1
    stages = {lab["stage"] for lab, _ in samples["pirqa_job_stage_duration_seconds_count"]}
    assert {"download", "read", "crop", "project", "previews", "store"} <= stages
    assert any(v > 0 for _, v in samples["pirqa_points_processed_total"])
    assert {lab["queue"] for lab, _ in samples["pirqa_queue_depth"]} >= set(q.QUEUES)
    assert not any("job_id" in lab or "team" in lab for series in samples.values()
                   for lab, _ in series)


def _copc_site(tmp_path: Path) -> tuple[Path, dict]:
    """The wall as a COPC survey (``pirqa index``), with small nodes so the bounds matter."""
    from pirqa.io import read_cloud, write_cloud
    from pirqa.io.copc import index_copc

    ply = tmp_path / "wall.ply"
    footprint = write_wall(ply)
    write_cloud(tmp_path / "site.laz", read_cloud(ply))
    index_copc(tmp_path / "site.laz", tmp_path / "site.copc.laz", node_points=2_000)
    return tmp_path / "site.copc.laz", footprint


def test_projection_of_a_copc_survey_reads_its_bounds(stack: Stack, engine,
                                                      tmp_path: Path) -> None:
    site, footprint = _copc_site(tmp_path)
    seeded = seed_projection_input(stack, site, footprint)
    job = wait_finished(engine, submit(engine, seeded))
    assert job.state == "succeeded", job.error
    assert sorted(a.name for a in artifacts(engine, job.id))[0] == "mcop.npz"


def test_a_copc_survey_with_a_broken_hierarchy_fails_the_job(stack: Stack, engine,
                                                             tmp_path: Path) -> None:
    import struct

    site, footprint = _copc_site(tmp_path)
    raw = bytearray(site.read_bytes())
    offset, size = struct.unpack_from("<QQ", raw, 375 + 54 + 5 * 8)
    raw[offset:offset + size] = bytes([0xFF]) * size
    site.write_bytes(bytes(raw))
    job = wait_finished(engine, submit(engine, seed_projection_input(stack, site, footprint)))
    assert job.state == "failed" and job.attempts == 1
    assert "site.copc.laz" in job.error and "hierarchy is broken" in job.error
    assert artifacts(engine, job.id) == []
