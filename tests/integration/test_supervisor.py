"""The embedded supervisor (issue 15, finding 8): ``pirqa serve``'s workers are supervised.

A dead worker main process stayed a zombie and was never started again; ``kill -9`` of
``pirqa serve`` orphaned its workers and beat (after a restart two beats ran); crashed
attempts left ``var/work/job-*`` folders nothing swept. Real processes, the embedded default
(SQLite, the local store, the filesystem broker).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fixtures_services import (
    FAST_JOBS_ENV,
    children,
    descendants,
    free_port,
    kill9_alone,
    processes_with_env,
    running,
    spawn,
    stop_process,
    wait_for,
    write_wall,
)
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa.commands.worker import WORKER_APPS
from pirqa.config import Settings
from pirqa.db import Site, Structure, Team, Upload, init_db, make_engine, new_id
from pirqa.errors import PirqaInputError
from pirqa.jobs import create_job, get_job, mark_enqueued
from pirqa.storage import store_from_settings, upload_key

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _settings(root: Path) -> Settings:
    return Settings.from_env({}, data_dir=root / "var", secret_key="embedded",
                             heartbeat_interval_s=1, job_lost_after_s=3, reconcile_interval_s=1)


def test_kill9_of_pirqa_serve_leaves_no_worker_or_beat_behind(tmp_path: Path) -> None:
    import httpx

    settings = _settings(tmp_path)
    stale = settings.data_dir / "work" / "job-deadbeef-x"
    stale.mkdir(parents=True)
    (stale / "cloud.laz").write_bytes(b"left by a crashed attempt")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update({"PIRQA_DATA_DIR": str(settings.data_dir), "PIRQA_SECRET_KEY": "embedded",
                "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)]),
                **FAST_JOBS_ENV})
    ours: set[int] = set()  # every process this test saw under its pirqa serve
    # a job that is running when pirqa serve is killed: the next serve finishes it
    init_db(settings.database_url)
    q.configure(settings)
    ids = _seed(settings, tmp_path, "killed-serve", length=30.0, height=2.0, step=0.015)
    engine = make_engine(settings.database_url)

    def serve() -> tuple[subprocess.Popen, set[int]]:
        port = free_port()
        with open(tmp_path / "serve.log", "ab") as log:
            proc = spawn([sys.executable, "-m", "pirqa.cli", "serve", "--port", str(port),
                          "--workers", "yes"], env=env, stdout=log, stderr=subprocess.STDOUT,
                         cwd=REPO)
        ours.add(proc.pid)
        # four worker main processes, their pool children and beat
        wait_for(lambda: len(descendants(proc.pid)) >= 9, timeout=120, interval=0.5,
                 what="the embedded workers, their pool children and beat")
        wait_for(lambda: httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200,
                 timeout=60, interval=0.3, what="pirqa serve to answer")
        time.sleep(2)
        family = descendants(proc.pid)
        ours.update(family)
        return proc, family

    procs: list[subprocess.Popen] = []
    try:
        first, family = serve()
        procs.append(first)
        assert not stale.exists()  # swept before the workers started
        job_id = _submit(engine, *ids)
        wait_for(lambda: _state(engine, job_id) == "running", timeout=90, interval=0.05,
                 what="the job to start")
        took = kill9_alone(first, family,
                           what="every worker, pool child and beat to die with pirqa serve")
        print(f"kill -9 of pirqa serve: {len(family)} descendants, all gone in {took:.1f} s")
        # started again on the same data folder: the lock died with the first one, and the
        # only processes of this folder are the new serve's (one beat, not two)
        second, family = serve()
        procs.append(second)
        assert processes_with_env("PIRQA_DATA_DIR", str(settings.data_dir)) == \
            {second.pid} | family
        # the job the kill interrupted is resent (its heartbeat stopped) and runs once more
        state, attempts, error = wait_for(lambda: _finished(engine, job_id), timeout=240,
                                          interval=0.5, what="the interrupted job")
        assert (state, attempts) == ("succeeded", 2), error
        _assert_artifacts_once(engine, settings, ids[0], job_id)
        second.send_signal(signal.SIGTERM)
        assert second.wait(timeout=60) == 0
        wait_for(lambda: not any(running(p) for p in family), timeout=30, interval=0.2,
                 what="the workers to stop with pirqa serve")
    finally:
        for pid in ours:  # only what this test started, by the pids it recorded
            if running(pid):
                os.kill(pid, signal.SIGKILL)
        for proc in procs:
            stop_process(proc, timeout=5, group=False)
        engine.dispose()


def _seed(settings: Settings, tmp_path: Path, name: str = "supervised",
          **wall: float) -> tuple[str, str, str]:
    cloud = tmp_path / f"{name}.xyz"
    footprint = write_wall(cloud, **({"length": 3.0, "height": 1.2} | wall))
    store = store_from_settings(settings)
    engine = make_engine(settings.database_url)
    with Session(engine) as session:
        team = Team(name=name)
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
        ids = team.id, structure.id, uid
    engine.dispose()
    return ids


def test_a_killed_worker_main_process_is_restarted_and_the_job_runs_once(
        tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    init_db(settings.database_url)
    q.configure(settings)
    team_id, structure_id, upload_id = _seed(settings, tmp_path)
    workers = q.start_embedded_workers(settings, apps=WORKER_APPS)
    engine = make_engine(settings.database_url)
    try:
        # one set of embedded workers per data folder: a second would run a second beat
        with pytest.raises(PirqaInputError, match="run already"):
            q.start_embedded_workers(settings, apps=WORKER_APPS)
        index = next(i for i, p in enumerate(workers.procs) if "projection" in " ".join(p.args))
        old = workers.procs[index]
        time.sleep(3)
        os.kill(old.pid, signal.SIGKILL)  # the main process only, as a crash would
        wait_for(lambda: workers.restarts[index] == 1 and workers.procs[index].poll() is None,
                 timeout=30, interval=0.2, what="the projection worker to be started again")
        assert not running(old.pid)  # reaped: no zombie
        assert workers.procs[index].pid != old.pid
        job_id = _submit(engine, team_id, structure_id, upload_id)
        state, attempts, error = wait_for(lambda: _finished(engine, job_id), timeout=150,
                                          interval=0.5, what="the job on the restarted worker")
        assert (state, attempts) == ("succeeded", 1), error
        _assert_artifacts_once(engine, settings, team_id, job_id)

        # a crash mid-job: the main process dies and its pool child with it (a child left
        # running would finish the job beside the resent one); the supervisor starts the
        # worker again and the reconciler resends the lost job: it succeeds once
        ids = _seed(settings, tmp_path, "supervised-long", length=30.0, height=2.0, step=0.015)
        long_job = _submit(engine, *ids)
        wait_for(lambda: _state(engine, long_job) == "running", timeout=90, interval=0.05,
                 what="the long job to start")
        main = workers.procs[index]
        pool = children(main.pid)
        assert pool, "the projection worker has no pool child"
        os.kill(main.pid, signal.SIGKILL)
        assert _state(engine, long_job) == "running"  # killed mid-job
        wait_for(lambda: not any(running(p) for p in pool), timeout=10, interval=0.1,
                 what="the pool child to die with its main process")
        state, attempts, error = wait_for(lambda: _finished(engine, long_job), timeout=240,
                                          interval=0.5, what="the job killed mid-way")
        assert (state, attempts) == ("succeeded", 2), error
        assert workers.restarts[index] == 2
        _assert_artifacts_once(engine, settings, ids[0], long_job)
        assert workers.alive()
    finally:
        workers.stop(timeout=10)
        engine.dispose()
    assert not workers.alive()


def _submit(engine, team_id: str, structure_id: str, upload_id: str, kind: str = "project",
            params: dict | None = None) -> str:
    with Session(engine) as session:
        job = create_job(session, team_id=team_id, kind=kind, params=params or {},
                         structure_id=structure_id, upload_id=upload_id)
        mark_enqueued(session, job.id, task_id=q.enqueue_job(job.id, kind))
        return job.id


def _state(engine, job_id: str) -> str:
    with Session(engine) as session:
        return get_job(session, job_id).state


def _progress(engine, job_id: str) -> float:
    with Session(engine) as session:
        return get_job(session, job_id).progress


def _finished(engine, job_id: str):
    with Session(engine) as session:
        row = get_job(session, job_id)
        return row.state in ("succeeded", "failed") and (row.state, row.attempts, row.error)


def _assert_artifacts_once(engine, settings: Settings, team_id: str, job_id: str) -> None:
    """Each artifact once, and no object under the job's prefix that no row names."""
    from sqlalchemy import select

    from pirqa.db import Artifact

    with Session(engine) as session:
        rows = session.scalars(select(Artifact).where(Artifact.job_id == job_id)).all()
        keys = sorted(a.object_key for a in rows)
        assert rows and len({a.name for a in rows}) == len(rows)
    stored = store_from_settings(settings).list(f"teams/{team_id}/jobs/{job_id}/")
    assert sorted(o.key for o in stored) == keys


def test_an_inference_child_killed_mid_job_is_replaced_and_the_job_runs_once(
        tmp_path: Path) -> None:
    """The pool child of the inference worker killed with -9 in the middle of a ``complete``
    job: the worker starts another child, the reconciler resends the job, and the new child
    finishes it. The last session saw, in 1 of 5 such kills, the new child die with SIGSEGV
    and the job use all its attempts; 6 of 6 runs of this on the embedded default
    (2026-12-20, load 8-14) ended at attempt 2 with no SIGSEGV."""
    settings = _settings(tmp_path).replace(job_lost_after_s=4)
    init_db(settings.database_url)
    q.configure(settings)
    # big enough that the completion is still running when the kill comes on an idle machine
    # (CI, 2026-12-21: with a 4 m wall the job had finished 2 s after its model stage)
    ids = _seed(settings, tmp_path, "inferred", length=12.0, height=1.5, step=0.02)
    workers = q.start_embedded_workers(settings, apps=WORKER_APPS)
    engine = make_engine(settings.database_url)
    try:
        index = next(i for i, p in enumerate(workers.procs) if "inference" in " ".join(p.args))
        job_id = _submit(engine, *ids, kind="complete",
                         params={"guide_height": 1.5, "mesh": False, "tile": 256,
                                 "adapt_minutes": 0})
        # killed in the completion itself (past the model and the cloud's reading)
        wait_for(lambda: _state(engine, job_id) == "running" and _progress(engine, job_id) > 0.2,
                 timeout=300, interval=0.05, what="the complete job to be under way")
        child = children(workers.procs[index].pid)
        assert len(child) == 1, child
        os.kill(child.pop(), signal.SIGKILL)
        # the kill must have landed inside the first attempt, or this tests nothing
        assert _state(engine, job_id) == "running", "the job ended before its child was killed"
        state, attempts, error = wait_for(lambda: _finished(engine, job_id), timeout=400,
                                          interval=0.5, what="the job after its child died")
        assert (state, attempts) == ("succeeded", 2), error
        _assert_artifacts_once(engine, settings, ids[0], job_id)
        assert workers.restarts[index] == 0  # the main process never died
        log = (settings.data_dir / "logs" / "worker-inference.log").read_text(errors="replace")
        assert "SIGSEGV" not in log and "signal 11" not in log
    finally:
        workers.stop(timeout=10)
        engine.dispose()


# ------------------------------- 9. X-Forwarded-For was trusted from loopback (uvicorn's default)


def test_x_forwarded_for_is_ignored_unless_a_proxy_is_configured(tmp_path: Path) -> None:
    import httpx
    from fixtures_services import start_api

    from pirqa.commands.admin import create_key, create_team

    settings = _settings(tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update({"PIRQA_DATA_DIR": str(settings.data_dir), "PIRQA_SECRET_KEY": "embedded",
                "PIRQA_AUTH_FAIL_BURST": "5", "PIRQA_AUTH_FAIL_PER_MINUTE": "1",
                "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])})
    proc, url = start_api(env, tmp_path / "api.log")
    try:
        _team_id, name = create_team(settings.database_url, "proxied")
        op = {"Authorization": "Bearer "
              + create_key(settings.database_url, team=name, role="operator")[1]}
        # the audit log names the connection's address, not a forged one
        with httpx.Client(timeout=10) as c:
            r = c.post(f"{url}/v1/teams", headers={**op, "X-Forwarded-For": "6.6.6.6"},
                       json={"name": "made-behind-a-forged-header"})
            assert r.status_code == 201, r.text
            events = c.get(f"{url}/v1/audit?action=team.create", headers=op).json()["items"]
        assert [e["client_addr"] for e in events if e["actor"].startswith("key:")] == [
            "127.0.0.1"]
        # the attack: a new forged address with every guess dodged the limiter
        codes = [httpx.get(f"{url}/v1/sites", timeout=10, headers={
            "Authorization": "Bearer pq_" + "0" * 43,
            "X-Forwarded-For": f"10.0.0.{i}"}).status_code for i in range(8)]
        assert codes[:5] == [401] * 5 and codes[5:] == [429] * 3, codes
    finally:
        proc.stop()
