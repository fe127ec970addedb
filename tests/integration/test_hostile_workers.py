"""Hardening round two (issue 15) at the worker: the attacks that reach a Celery worker.

Jobs are submitted as in ``test_workers.py`` (``create_job`` + ``enqueue_job``), on the real
PostgreSQL, SeaweedFS and Redis of the stack.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from fixtures_services import Stack, seed_projection_input, wait_for
from sqlalchemy import update
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa.db import Job, Team, make_engine
from pirqa.jobs import create_job, get_job, mark_enqueued

pytestmark = pytest.mark.integration

MiB = 2**20


@pytest.fixture(scope="module")
def engine(stack: Stack):
    q.configure(stack.settings())
    eng = make_engine(stack.database_url)
    yield eng
    eng.dispose()


def _submit(engine, seeded, kind: str = "project") -> str:
    with Session(engine) as session:
        job = create_job(session, team_id=seeded.team_id, kind=kind,
                         structure_id=seeded.structure_id, upload_id=seeded.upload_id,
                         params={})
        job_id = job.id
        mark_enqueued(session, job_id, task_id=q.enqueue_job(job_id, kind))
    return job_id


def _finished(engine, job_id: str, timeout: float = 120.0) -> Job:
    def done():
        with Session(engine, expire_on_commit=False) as session:
            job = get_job(session, job_id)
            if job is not None and job.state in ("succeeded", "failed", "cancelled"):
                session.expunge(job)
                return job
            return None

    return wait_for(done, timeout=timeout, interval=0.3, what=f"job {job_id} to finish")


def _peak_rss(pid: int) -> int:
    """Peak resident memory (VmHWM) of the worker's pool children, in bytes."""
    peaks = []
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    for child in children:
        for line in Path(f"/proc/{child}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                peaks.append(int(line.split()[1]) * 1024)
    return max(peaks, default=0)


# ------------------------------------------------------------------ 2. decompression bomb


def test_a_laz_bomb_is_refused_by_the_worker_without_growing_it(stack: Stack, engine,
                                                               tmp_path: Path) -> None:
    bomb = tmp_path / "bomb.laz"
    header = laspy.LasHeader(point_format=3, version="1.4")
    header.scales, header.offsets = [0.001] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x = las.y = las.z = np.zeros(6_000_000)  # 6 M identical points: about 70 KB
    las.write(bomb)
    assert bomb.stat().st_size < 200_000
    footprint = {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {},
        "geometry": {"type": "LineString", "coordinates": [[-1.0, 0.0], [1.0, 0.0]]}}]}
    seeded = seed_projection_input(stack, bomb, footprint)
    budget = 1_000_000
    with Session(engine) as session:
        session.execute(update(Team).where(Team.id == seeded.team_id)
                        .values(quota_job_points=budget))
        session.commit()
    worker = stack.procs["projection"]
    assert worker.proc is not None
    # warm the pool child up with a job that fails in the same stage (a LAZ file cut short):
    # it imports what a projection imports, so the peak measured next is the job's own
    warm = tmp_path / "warm.laz"
    warm.write_bytes(bomb.read_bytes()[:400])
    warmed = _finished(engine, _submit(engine, seed_projection_input(stack, warm, footprint)))
    assert warmed.state == "failed" and "warm.laz" in warmed.error
    before = _peak_rss(worker.proc.pid)
    job = _finished(engine, _submit(engine, seeded))
    assert job.state == "failed" and job.attempts == 1  # bad input: not retried
    assert "bomb.laz" in job.error and "6,000,000 points" in job.error
    assert "budget of 1,000,000" in job.error
    after = _peak_rss(worker.proc.pid)
    print(f"projection worker peak RSS: {before / MiB:.0f} MiB before the bomb, "
          f"{after / MiB:.0f} MiB after")
    # decoding would add 6 M x ~70 B = 400 MiB; the refusal stays within the budget's worth
    # (1 M points x 24 B) plus the job's own bookkeeping
    assert before > 0 and after - before < 24 * MiB + 40 * MiB, (before, after)


# ----------------------------------------------------- 6. artifacts ignored the storage quota


def test_a_job_cannot_store_artifacts_past_the_teams_storage_quota(stack: Stack, engine,
                                                                  tmp_path: Path) -> None:
    from fixtures_services import write_wall
    from sqlalchemy import select

    from pirqa.db import Artifact
    from pirqa.jobs import storage_used

    path = tmp_path / "wall.ply"
    seeded = seed_projection_input(stack, path, write_wall(path, length=4.0, height=1.5))
    with Session(engine) as session:
        uploads, artifacts = storage_used(session, team_id=seeded.team_id)
        quota = uploads + artifacts + 1000  # room for a small preview at most
        session.execute(update(Team).where(Team.id == seeded.team_id)
                        .values(quota_storage_bytes=quota))
        session.commit()
    job = _finished(engine, _submit(engine, seeded))
    assert job.state == "failed" and job.attempts == 1, job.error
    assert "storage quota" in job.error and "bytes are used" in job.error, job.error
    with Session(engine) as session:
        used = sum(storage_used(session, team_id=seeded.team_id))
        stored = session.scalars(select(Artifact).where(Artifact.job_id == job.id)).all()
    assert used <= quota, (used, quota)
    # and nothing is in the object store that the quota does not count
    keys = {o.key for o in stack_store(stack).list(f"teams/{seeded.team_id}/jobs/{job.id}/")}
    assert keys == {a.object_key for a in stored}


def stack_store(stack: Stack):
    from pirqa.storage import store_from_settings

    return store_from_settings(stack.settings())
