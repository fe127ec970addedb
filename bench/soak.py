"""Soak: several teams submit many small ``project`` jobs at once while a worker is killed.

On loopback, with real services: a fresh PostgreSQL database, a Redis database of its own as
broker, a SeaweedFS S3 server, ``pirqa serve`` (the API), two projection workers and beat.
Each team has its clients; each client submits a job (with an Idempotency-Key, resent on a
transport error), polls the status of one of its jobs, waits a moment, and again, for a bounded
time. Half-way through, one projection worker is killed with SIGKILL (its pool too) and started
again a few seconds later. Then the submitting stops and the jobs drain.

Reported: jobs submitted / succeeded / failed / lost (not finished when the drain ends: must be
0), duplicated artifacts (an artifact name twice for a job, or an object under a job's prefix
that no artifact row names: must be 0), jobs that needed more than one attempt, and the API's
latency (p50/p99 of every request the clients made) and errors.

    python bench/soak.py --out out/soak.json [--duration 60] [--teams 4]

``main(out_path)`` runs it with the defaults, writes the JSON (with a ``markdown`` section for
BENCHMARKS.md) and returns it; ``bench/run_all.py`` calls it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
# the integration suite's helpers start the real services (SeaweedFS, workers, the API)
sys.path.insert(0, str(ROOT / "tests" / "integration"))
sys.path.insert(0, str(ROOT / "bench"))

from api_load import _percentile  # noqa: E402 - after the path it is found on

FINISHED = ("succeeded", "failed", "cancelled")


class Clients:
    """The submitting clients of every team, their latencies and their jobs."""

    def __init__(self, base: str, teams: list[dict[str, str]], *, per_team: int,
                 interval_s: float, seed: int = 0) -> None:
        self.base, self.teams, self.per_team, self.interval_s = base, teams, per_team, interval_s
        self.latency: dict[str, list[float]] = {"submit": [], "status": []}
        self.errors: list[str] = []
        self.jobs: dict[str, str] = {}  # job id -> team id
        self.duplicate_submits = 0
        self._lock = threading.Lock()
        self._rng = random.Random(seed)

    def _request(self, http: httpx.Client, op: str, method: str, url: str,
                 **kwargs: Any) -> httpx.Response | None:
        t0 = time.perf_counter()
        try:
            r = http.request(method, url, **kwargs)
        except httpx.HTTPError as exc:
            with self._lock:
                self.errors.append(f"{op} {type(exc).__name__}")
            return None
        with self._lock:
            self.latency[op].append(time.perf_counter() - t0)
            if r.status_code >= 400:
                self.errors.append(f"{op} {r.status_code}: {r.text[:100]}")
        return r

    def _submit(self, http: httpx.Client, team: dict[str, str]) -> str | None:
        body = {"kind": "project", "structure_id": team["structure_id"],
                "upload_id": team["upload_id"]}
        key = uuid.uuid4().hex
        for _ in range(3):  # a transport error: send the same request again, same key
            r = self._request(http, "submit", "POST", "/v1/jobs", json=body,
                              headers={"Idempotency-Key": key})
            if r is not None and r.status_code in (200, 202):
                job_id = r.json()["id"]
                with self._lock:
                    if job_id in self.jobs:
                        self.duplicate_submits += 1
                    self.jobs[job_id] = team["team_id"]
                return job_id
            if r is not None:
                return None
        return None

    def _client(self, team: dict[str, str], deadline: float, delay: float) -> None:
        time.sleep(delay)
        mine: list[str] = []
        with httpx.Client(base_url=self.base, timeout=30,
                          headers={"Authorization": f"Bearer {team['key']}"}) as http:
            while time.monotonic() < deadline:
                job_id = self._submit(http, team)
                if job_id:
                    mine.append(job_id)
                if mine:
                    self._request(http, "status", "GET", f"/v1/jobs/{self._rng.choice(mine)}")
                time.sleep(self.interval_s * (0.5 + self._rng.random()))

    def run(self, duration_s: float) -> list[threading.Thread]:
        deadline = time.monotonic() + duration_s
        threads = [threading.Thread(target=self._client, daemon=True,
                                    args=(team, deadline, i * self.interval_s / self.per_team))
                   for team in self.teams for i in range(self.per_team)]
        for t in threads:
            t.start()
        return threads


def _seed_team(base: str, db_url: str, name: str, cloud: Path, footprint: dict) -> dict:
    import hashlib

    from pirqa.commands.admin import create_key, create_team

    team_id, _ = create_team(db_url, name)
    key = create_key(db_url, team=name, role="member")[1]
    data = cloud.read_bytes()
    with httpx.Client(base_url=base, timeout=30,
                      headers={"Authorization": f"Bearer {key}"}) as c:
        site = c.post("/v1/sites", json={"name": "soak", "crs": "EPSG:32718"})
        site.raise_for_status()
        st = c.post(f"/v1/sites/{site.json()['id']}/structures",
                    json={"name": "wall", "footprint": footprint})
        st.raise_for_status()
        up = c.post("/v1/uploads", json={"filename": "wall.ply", "size_bytes": len(data),
                                         "sha256": hashlib.sha256(data).hexdigest()})
        up.raise_for_status()
        uid = up.json()["id"]
        c.put(f"/v1/uploads/{uid}/parts/1", content=data).raise_for_status()
        c.post(f"/v1/uploads/{uid}/commit").raise_for_status()
    return {"team_id": team_id, "key": key, "structure_id": st.json()["id"], "upload_id": uid}


def _projection_worker(name: str, root: Path, env: dict[str, str]):
    from fixtures_services import Proc

    argv = [sys.executable, "-m", "pirqa.cli", "worker", "--queues", "projection",
            "--hostname", f"{name}-{uuid.uuid4().hex[:6]}@soak", "--loglevel", "INFO"]
    return Proc(name, argv, root / f"{name}.log").start(env)


def _wait_ready(proc, start: int, timeout: float = 90) -> None:
    from fixtures_services import wait_for

    def ready() -> bool:
        if not proc.alive():
            raise RuntimeError(f"{proc.name} exited")
        with open(proc.log, "rb") as f:
            f.seek(start)
            return b" ready." in f.read()

    wait_for(ready, timeout=timeout, interval=0.2, what=f"{proc.name} to start")


def _check(db_url: str, store: Any, jobs: dict[str, str]) -> dict[str, Any]:
    """States of the submitted jobs and their artifacts, from the database and the store."""
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from pirqa.db import Artifact, Job, make_engine

    engine = make_engine(db_url)
    try:
        with Session(engine) as s:
            rows = {j.id: j for j in s.scalars(select(Job).where(Job.id.in_(list(jobs))))}
            arts: dict[str, list[Artifact]] = {}
            for a in s.scalars(select(Artifact).where(Artifact.job_id.in_(list(jobs)))):
                arts.setdefault(a.job_id, []).append(a)
            states = Counter(rows[j].state if j in rows else "missing" for j in jobs)
            retried = sum(1 for j in rows.values() if j.attempts > 1)
            duplicated = incomplete = 0
            for job_id, team_id in jobs.items():
                job = rows.get(job_id)
                if job is None or job.state != "succeeded":
                    continue
                names = [a.name for a in arts.get(job_id, [])]
                keys = {a.object_key for a in arts.get(job_id, [])}
                stored = [o.key for o in store.list(f"teams/{team_id}/jobs/{job_id}/")]
                duplicated += (len(names) - len(set(names))) + len(set(stored) - keys)
                incomplete += int(len(names) < 5 or not keys <= set(stored))
            errors = Counter((rows[j].error or "")[:80] for j in jobs
                             if j in rows and rows[j].state == "failed")
    finally:
        engine.dispose()
    return {"states": dict(states), "retried": retried, "duplicated_artifacts": duplicated,
            "incomplete_artifacts": incomplete, "failure_reasons": dict(errors.most_common(3))}


def run(*, teams: int = 4, clients_per_team: int = 2, duration_s: float = 60.0,
        interval_s: float = 2.0, kill_after_s: float | None = None, down_s: float = 5.0,
        drain_s: float = 300.0) -> dict[str, Any]:
    """Start the services, soak them, stop everything; return the measurements."""
    from fixtures_services import (
        Stack,
        create_database,
        drop_database,
        lock_redis_db,
        run_env,
        start_api,
        start_seaweedfs,
        stop_process,
        unlock_redis_db,
        wall_cloud,
    )

    from pirqa.db import init_db
    from pirqa.io import write_cloud
    from pirqa.storage import store_from_settings

    root = Path(tempfile.mkdtemp(prefix="pirqa-soak-"))
    s3 = start_seaweedfs(root / "seaweed")
    db_url = create_database("pirqa_soak")
    token = uuid.uuid4().hex
    redis_n = lock_redis_db(token)
    broker = f"redis://127.0.0.1:6379/{redis_n}"
    env = run_env(root, s3, db_url, broker)
    env["PIRQA_LOG_LEVEL"] = "warning"
    stack = Stack(root=root, env=env, s3=s3, database_url=db_url, broker_url=broker)
    workers: dict[str, Any] = {}
    api = None
    try:
        init_db(db_url)
        stack.worker("maintenance")
        for name in ("projection-a", "projection-b"):
            workers[name] = _projection_worker(name, root, env)
        for proc in workers.values():
            _wait_ready(proc, 0)
        api, base = start_api(env, root / "api.log")
        cloud, footprint = wall_cloud(length=2.0, height=1.0, step=0.04)
        write_cloud(root / "wall.ply", cloud)
        seeded = [_seed_team(base, db_url, f"soak-{i}-{uuid.uuid4().hex[:6]}",
                             root / "wall.ply", footprint) for i in range(teams)]
        clients = Clients(base, seeded, per_team=clients_per_team, interval_s=interval_s)
        t0 = time.monotonic()
        threads = clients.run(duration_s)
        # half-way: SIGKILL one worker and its pool, start it again after a while
        time.sleep(kill_after_s if kill_after_s is not None else duration_s / 2)
        victim = workers["projection-a"]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(victim.proc.pid, signal.SIGKILL)
        victim.proc.wait(timeout=10)
        killed_at = time.monotonic() - t0
        time.sleep(down_s)
        start = victim.log.stat().st_size
        workers["projection-a"] = victim = _projection_worker("projection-a", root, env)
        _wait_ready(victim, start)
        for t in threads:
            t.join()
        submitted_for = time.monotonic() - t0
        store = store_from_settings(stack.settings())
        deadline = time.monotonic() + drain_s
        while True:
            report = _check(db_url, store, clients.jobs)
            unfinished = sum(n for s, n in report["states"].items() if s not in FINISHED)
            if unfinished == 0 or time.monotonic() > deadline:
                break
            time.sleep(2)
        drained_after = time.monotonic() - t0 - submitted_for
    finally:
        if api is not None:
            api.stop()
        for proc in workers.values():
            proc.stop()
        stack.stop_all()
        stop_process(s3.proc, timeout=2)
        drop_database(db_url)
        unlock_redis_db(redis_n, token)
    states = report["states"]
    lat = clients.latency["submit"] + clients.latency["status"]
    result: dict[str, Any] = {
        "teams": teams, "clients": teams * clients_per_team,
        "submit_window_s": round(submitted_for, 1), "worker_killed_at_s": round(killed_at, 1),
        "worker_down_s": down_s, "drain_s": round(drained_after, 1),
        "submitted": len(clients.jobs), "succeeded": states.get("succeeded", 0),
        "failed": states.get("failed", 0), "cancelled": states.get("cancelled", 0),
        "lost": sum(n for s, n in states.items() if s not in FINISHED),
        "duplicated_artifacts": report["duplicated_artifacts"],
        "incomplete_artifacts": report["incomplete_artifacts"],
        "duplicate_jobs_from_resubmits": clients.duplicate_submits,
        "retried_jobs": report["retried"], "failure_reasons": report["failure_reasons"],
        "api_requests": len(lat), "api_errors": len(clients.errors),
        "api_error_samples": sorted(set(clients.errors))[:5],
        "api_p50_ms": round(_percentile(lat, 0.50) * 1000, 2),
        "api_p99_ms": round(_percentile(lat, 0.99) * 1000, 2),
        "submit_p99_ms": round(_percentile(clients.latency["submit"], 0.99) * 1000, 2),
        "status_p99_ms": round(_percentile(clients.latency["status"], 0.99) * 1000, 2),
    }
    result["ok"] = (result["lost"] == 0 and result["duplicated_artifacts"] == 0
                    and result["failed"] == 0 and result["incomplete_artifacts"] == 0)
    return result


def markdown(r: dict[str, Any]) -> str:
    """The result as a BENCHMARKS.md section."""
    return "\n".join([
        f"### Soak ({r['teams']} teams, {r['clients']} clients, {r['submit_window_s']} s of "
        f"submissions, one projection worker SIGKILLed at {r['worker_killed_at_s']} s and "
        f"restarted {r['worker_down_s']} s later; PostgreSQL, Redis, SeaweedFS, loopback)", "",
        "| submitted | succeeded | failed | lost | duplicated artifacts | retried jobs | "
        "drain (s) |", "|---:|---:|---:|---:|---:|---:|---:|",
        f"| {r['submitted']} | {r['succeeded']} | {r['failed']} | {r['lost']} | "
        f"{r['duplicated_artifacts']} | {r['retried_jobs']} | {r['drain_s']} |", "",
        f"API: {r['api_requests']} requests, {r['api_errors']} errors, p50 {r['api_p50_ms']} ms, "
        f"p99 {r['api_p99_ms']} ms (submit p99 {r['submit_p99_ms']} ms, status p99 "
        f"{r['status_p99_ms']} ms). Nothing lost or duplicated: "
        f"{'yes' if r['ok'] else 'NO'}.", ""])


def main(out_path: str | os.PathLike | None = None, **kwargs: Any) -> dict[str, Any]:
    """Run the soak; write the JSON result (with its markdown) to ``out_path``; return it."""
    result = run(**kwargs)
    result["markdown"] = markdown(result)
    if out_path is not None:
        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=None)
    parser.add_argument("--teams", type=int, default=4)
    parser.add_argument("--clients-per-team", type=int, default=2)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--interval", type=float, default=2.0)
    args = parser.parse_args()
    res = main(args.out, teams=args.teams, clients_per_team=args.clients_per_team,
               duration_s=args.duration, interval_s=args.interval)
    print(res["markdown"])
    sys.exit(0 if res["ok"] else 1)
