"""API load benchmark: 50 concurrent clients submitting and polling jobs on loopback.

A live API (``pirqa serve`` in a subprocess, uvicorn, ``--api-workers`` processes) runs on a
fresh PostgreSQL database with the machine's Redis as broker (the embedded filesystem broker if
Redis does not answer) and no job workers, so that the numbers are the API's own: each client
submits a ``project`` job (with an Idempotency-Key) and polls its status a few times, over and
over, for a bounded time.

Two runs: *paced*, where each client waits ``--poll-interval`` seconds between its requests
(``pirqa.client.wait_job`` polls once a second; the default here, 0.5 s, is twice as eager),
which is the load the target is about; and *saturated*, where the clients send their next
request the moment the last one answers, which measures the API's capacity (latency there is
queueing: 50 clients over N requests a second wait about 50 / N seconds each).

    python bench/api_load.py --out out/api_load.json [--clients 50] [--duration 20]

``main(out_path)`` runs it with the defaults, writes the JSON result and returns it
(``bench/run_all.py`` calls it). Target: p99 under 100 ms for submit and status, zero errors.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

PG_ADMIN_URL = os.environ.get("PIRQA_BENCH_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("PIRQA_BENCH_REDIS", "redis://127.0.0.1:6379")
POLLS_PER_SUBMIT = 4
TARGET_P99_S = 0.100


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    k = (len(ordered) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (k - lo)


# ------------------------------------------------------------------------------------ setup


def _create_database() -> str:
    import psycopg

    name = f"pirqa_bench_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"


def _drop_database(url: str) -> None:
    import psycopg

    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{url.rsplit("/", 1)[1]}" WITH (FORCE)')


def _broker() -> tuple[str, Any]:
    """A Redis database of our own (locked), or '' for the embedded broker."""
    try:
        import redis

        for n in range(15, 0, -1):
            client = redis.Redis.from_url(f"{REDIS_URL}/{n}", socket_connect_timeout=1)
            token = uuid.uuid4().hex
            if client.set("pirqa:test-lock", token, nx=True, ex=3600):
                client.flushdb()
                client.set("pirqa:test-lock", token, ex=3600)
                return f"{REDIS_URL}/{n}", client
    except Exception:  # noqa: BLE001 - no Redis: fall back to the embedded broker
        pass
    return "", None


def _wall_ply(path: Path) -> dict:
    import numpy as np

    from pirqa.cloud import PointCloud
    from pirqa.io import write_cloud

    s, z = np.meshgrid(np.arange(0, 2.0, 0.05), np.arange(0, 1.0, 0.05))
    xyz = np.column_stack([s.ravel(), np.zeros(s.size), z.ravel()])
    origin = np.array([500000.0, 8600000.0, 3000.0])
    write_cloud(path, PointCloud(xyz=xyz, origin=origin))
    return {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {},
        "geometry": {"type": "LineString", "coordinates": [[origin[0], origin[1]],
                                                           [origin[0] + 2.0, origin[1]]]}}]}


def _seed(base_url: str, key: str, root: Path) -> tuple[str, str]:
    """One site, structure and committed upload that every submitted job points at."""
    with httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {key}"},
                      timeout=30) as c:
        footprint = _wall_ply(root / "wall.ply")
        site = c.post("/v1/sites", json={"name": "bench", "crs": "EPSG:32718"})
        site.raise_for_status()
        st = c.post(f"/v1/sites/{site.json()['id']}/structures",
                    json={"name": "wall", "footprint": footprint})
        st.raise_for_status()
        data = (root / "wall.ply").read_bytes()
        up = c.post("/v1/uploads", json={"filename": "wall.ply", "size_bytes": len(data),
                                         "sha256": hashlib.sha256(data).hexdigest()})
        up.raise_for_status()
        uid = up.json()["id"]
        c.put(f"/v1/uploads/{uid}/parts/1", content=data).raise_for_status()
        c.post(f"/v1/uploads/{uid}/commit").raise_for_status()
        return st.json()["id"], uid


# ------------------------------------------------------------------------------------- load


def _server_time(response: httpx.Response) -> float:
    """The API's own time for a request (its Server-Timing header), seconds; NaN if absent."""
    head = response.headers.get("server-timing", "")
    for part in head.split(";"):
        if part.strip().startswith("dur="):
            return float(part.strip()[4:]) / 1000
    return float("nan")


async def _client(http: httpx.AsyncClient, deadline: float, structure_id: str, upload_id: str,
                  out: dict[str, list], pause: float, rng) -> None:
    body = {"kind": "project", "structure_id": structure_id, "upload_id": upload_id}
    if pause:  # clients start out of step, as independent users do
        await asyncio.sleep(rng.uniform(0, pause))
    while time.perf_counter() < deadline:
        t0 = time.perf_counter()
        try:
            r = await http.post("/v1/jobs", json=body,
                                headers={"Idempotency-Key": uuid.uuid4().hex})
            out["submit"].append(time.perf_counter() - t0)
            out["submit_server"].append(_server_time(r))
            if r.status_code != 202:
                out["errors"].append(f"submit {r.status_code}: {r.text[:120]}")
                continue
            job_id = r.json()["id"]
        except httpx.HTTPError as exc:
            out["errors"].append(f"submit {type(exc).__name__}")
            continue
        for _ in range(POLLS_PER_SUBMIT):
            if pause:
                await asyncio.sleep(pause)
            if time.perf_counter() >= deadline:
                break
            t0 = time.perf_counter()
            try:
                r = await http.get(f"/v1/jobs/{job_id}")
                out["status"].append(time.perf_counter() - t0)
                out["status_server"].append(_server_time(r))
                if r.status_code != 200:
                    out["errors"].append(f"status {r.status_code}")
            except httpx.HTTPError as exc:
                out["errors"].append(f"status {type(exc).__name__}")
        if pause:
            await asyncio.sleep(pause)


async def _load(base_url: str, key: str, structure_id: str, upload_id: str, *, clients: int,
                duration_s: float, warmup_s: float, pause: float) -> dict[str, list]:
    import random

    rng = random.Random(7)
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base_url, limits=limits, timeout=30,
                                 headers={"Authorization": f"Bearer {key}"}) as http:
        warm: dict[str, list] = {"submit": [], "status": [], "errors": [], "submit_server": [],
                                 "status_server": []}
        await asyncio.gather(*(_client(http, time.perf_counter() + warmup_s, structure_id,
                                       upload_id, warm, pause, rng) for _ in range(clients)))
        out: dict[str, list] = {"submit": [], "status": [], "errors": [], "submit_server": [],
                                "status_server": []}
        t0 = time.perf_counter()
        await asyncio.gather(*(_client(http, t0 + duration_s, structure_id, upload_id, out,
                                       pause, rng) for _ in range(clients)))
        out["elapsed"] = [time.perf_counter() - t0]
        return out


def run(*, clients: int = 50, duration_s: float = 20.0, warmup_s: float = 2.0,
        poll_interval: float = 0.5, api_workers: int = 2) -> dict[str, Any]:
    """Start the API, run the load, stop everything; return the measurements.

    ``poll_interval`` 0 runs the clients flat out (saturation)."""
    from pirqa.commands.admin import create_key, create_team
    from pirqa.db import init_db

    root = Path(tempfile.mkdtemp(prefix="pirqa-bench-"))
    db_url = _create_database()
    broker_url, redis_client = _broker()
    proc = None
    try:
        init_db(db_url)
        create_team(db_url, "bench")
        key = create_key(db_url, team="bench", role="member")[1]
        port = _free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
        env.update({"PIRQA_DATABASE_URL": db_url, "PIRQA_BROKER_URL": broker_url,
                    "PIRQA_DATA_DIR": str(root / "var"), "PIRQA_SECRET_KEY": "bench",
                    "PIRQA_LOG_LEVEL": "warning"})
        env.pop("PROMETHEUS_MULTIPROC_DIR", None)
        log = open(root / "api.log", "wb")  # noqa: SIM115 - the child writes it
        # the integration suite's spawn: the API dies with this process, even killed with -9
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "integration"))
        from fixtures_services import spawn

        proc = spawn([sys.executable, "-m", "pirqa.cli", "serve", "--host", "127.0.0.1",
                      "--port", str(port), "--workers", "no", "--api-workers", str(api_workers)],
                     env=env, stdout=log, stderr=subprocess.STDOUT)
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the API did not start:\n"
                                   + (root / "api.log").read_text(errors="replace")[-3000:])
            time.sleep(0.2)
        structure_id, upload_id = _seed(base, key, root)
        raw = asyncio.run(_load(base, key, structure_id, upload_id, clients=clients,
                                duration_s=duration_s, warmup_s=warmup_s,
                                pause=poll_interval))
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        _drop_database(db_url)
        if redis_client is not None:
            with contextlib.suppress(Exception):
                redis_client.flushdb()
    elapsed = raw["elapsed"][0]
    result: dict[str, Any] = {
        "clients": clients, "duration_s": round(elapsed, 2), "poll_interval_s": poll_interval,
        "api_workers": api_workers,
        "broker": "redis" if broker_url else "embedded filesystem",
        "database": "postgresql", "errors": len(raw["errors"]),
        "error_samples": sorted(set(raw["errors"]))[:5],
    }
    for op in ("submit", "status"):
        lat = raw[op]
        result[op] = {"requests": len(lat), "per_s": round(len(lat) / elapsed, 1),
                      "p50_ms": round(_percentile(lat, 0.50) * 1000, 2),
                      "p99_ms": round(_percentile(lat, 0.99) * 1000, 2),
                      "max_ms": round(max(lat) * 1000, 2) if lat else None}
        server = [t for t in raw[op + "_server"] if t == t]
        result[op]["server_p50_ms"] = round(_percentile(server, 0.50) * 1000, 2)
        result[op]["server_p99_ms"] = round(_percentile(server, 0.99) * 1000, 2)
    result["meets_target"] = (result["errors"] == 0 and all(
        result[op]["p99_ms"] < TARGET_P99_S * 1000 for op in ("submit", "status")))
    return result


def _table(result: dict[str, Any]) -> list[str]:
    lines = ["| operation | requests | per second | p50 (ms) | p99 (ms) | max (ms) |",
             "|---|---:|---:|---:|---:|---:|"]
    for op, label in (("submit", "submit `POST /v1/jobs`"),
                      ("status", "status `GET /v1/jobs/{id}`")):
        r = result[op]
        lines.append(f"| {label} | {r['requests']} | {r['per_s']} | {r['p50_ms']} | "
                     f"{r['p99_ms']} | {r['max_ms']} |")
    return lines


def _median_run(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One result whose figures are the medians over ``runs`` (the runs themselves kept)."""
    import statistics

    out = {k: v for k, v in runs[0].items() if k not in ("submit", "status")}
    for op in ("submit", "status"):
        out[op] = {field: round(statistics.median(r[op][field] for r in runs), 2)
                   for field in runs[0][op] if runs[0][op][field] is not None}
        out[op]["requests"] = int(sum(r[op]["requests"] for r in runs))
    out["errors"] = sum(r["errors"] for r in runs)
    out["error_samples"] = sorted({e for r in runs for e in r["error_samples"]})[:5]
    out["duration_s"] = round(sum(r["duration_s"] for r in runs), 2)
    out["meets_target"] = out["errors"] == 0 and all(
        out[op]["p99_ms"] < TARGET_P99_S * 1000 for op in ("submit", "status"))
    out["runs"] = runs
    return out


def markdown(results: dict[str, Any]) -> str:
    """Both loads as a BENCHMARKS.md section."""
    paced, flat = results["paced"], results["saturated"]
    n = len(paced["runs"])
    lines = [f"### API load ({paced['clients']} concurrent clients, PostgreSQL, "
             f"{paced['broker']} broker, {paced['api_workers']} API processes, loopback)", "",
             f"**Paced** ({n} runs, {paced['duration_s']} s in all; each client waits "
             f"{paced['poll_interval_s']} s between requests); medians over the runs, "
             "requests summed:", ""]
    lines += _table(paced)
    per_run = "; ".join(f"submit {r['submit']['p99_ms']:.0f} / status {r['status']['p99_ms']:.0f}"
                        for r in paced["runs"])
    lines += ["", f"p99 (ms) of each run: {per_run}. Server-side (the API's Server-Timing) "
                  f"median p99: submit {paced['submit']['server_p99_ms']:.0f} ms, status "
                  f"{paced['status']['server_p99_ms']:.0f} ms.", "",
              f"Errors: {paced['errors']}. Target (p99 < 100 ms for submit and status, no "
              f"errors): {'met' if paced['meets_target'] else 'NOT met'}.", "",
              f"**Saturated** ({flat['duration_s']} s; each client sends its next request as "
              "soon as the last one answers: capacity, and the queueing it costs):", ""]
    lines += _table(flat)
    lines += ["", f"Errors: {flat['errors']}. Capacity: "
                  f"{flat['submit']['per_s'] + flat['status']['per_s']:.0f} requests/s."]
    return "\n".join(lines) + "\n"


def main(out_path: str | os.PathLike | None = None, **kwargs: Any) -> dict[str, Any]:
    """Run the paced load ``repeats`` times and the saturated load once; write the JSON to
    ``out_path``; return it."""
    pause = kwargs.pop("poll_interval", 0.5)
    repeats = kwargs.pop("repeats", 3)
    paced = _median_run([run(poll_interval=pause, **kwargs) for _ in range(repeats)])
    results: dict[str, Any] = {"paced": paced, "saturated": run(poll_interval=0.0, **kwargs)}
    results["meets_target"] = paced["meets_target"]
    results["errors"] = paced["errors"] + results["saturated"]["errors"]
    results["markdown"] = markdown(results)
    if out_path is not None:
        Path(out_path).parent.mkdir(parents=True, exist_ok=True)
        Path(out_path).write_text(json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write the JSON result here")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of each load")
    parser.add_argument("--poll-interval", type=float, default=0.5,
                        help="seconds each client waits between requests in the paced run")
    parser.add_argument("--api-workers", type=int, default=2, help="API processes")
    parser.add_argument("--repeats", type=int, default=3, help="paced runs (medians)")
    args = parser.parse_args()
    res = main(args.out, clients=args.clients, duration_s=args.duration,
               poll_interval=args.poll_interval, api_workers=args.api_workers,
               repeats=args.repeats)
    print(res["markdown"])
    sys.exit(0 if res["errors"] == 0 else 1)
