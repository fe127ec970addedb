"""API load benchmark: 50 concurrent clients submitting and polling jobs on loopback.

A live API (``pirqa serve`` in a subprocess, uvicorn) runs on a fresh PostgreSQL database with
the machine's Redis as broker (the embedded filesystem broker if Redis does not answer) and no
workers, so that the numbers are the API's own: each client submits a ``project`` job (with an
Idempotency-Key) and polls its status a few times, over and over, for a bounded time.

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


async def _client(http: httpx.AsyncClient, deadline: float, structure_id: str, upload_id: str,
                  out: dict[str, list]) -> None:
    body = {"kind": "project", "structure_id": structure_id, "upload_id": upload_id}
    while time.perf_counter() < deadline:
        t0 = time.perf_counter()
        try:
            r = await http.post("/v1/jobs", json=body,
                                headers={"Idempotency-Key": uuid.uuid4().hex})
            out["submit"].append(time.perf_counter() - t0)
            if r.status_code != 202:
                out["errors"].append(f"submit {r.status_code}: {r.text[:120]}")
                continue
            job_id = r.json()["id"]
        except httpx.HTTPError as exc:
            out["errors"].append(f"submit {type(exc).__name__}")
            continue
        for _ in range(POLLS_PER_SUBMIT):
            if time.perf_counter() >= deadline:
                break
            t0 = time.perf_counter()
            try:
                r = await http.get(f"/v1/jobs/{job_id}")
                out["status"].append(time.perf_counter() - t0)
                if r.status_code != 200:
                    out["errors"].append(f"status {r.status_code}")
            except httpx.HTTPError as exc:
                out["errors"].append(f"status {type(exc).__name__}")


async def _load(base_url: str, key: str, structure_id: str, upload_id: str, *, clients: int,
                duration_s: float, warmup_s: float) -> dict[str, list]:
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base_url, limits=limits, timeout=30,
                                 headers={"Authorization": f"Bearer {key}"}) as http:
        warm: dict[str, list] = {"submit": [], "status": [], "errors": []}
        await asyncio.gather(*(_client(http, time.perf_counter() + warmup_s, structure_id,
                                       upload_id, warm) for _ in range(clients)))
        out: dict[str, list] = {"submit": [], "status": [], "errors": []}
        t0 = time.perf_counter()
        await asyncio.gather(*(_client(http, t0 + duration_s, structure_id, upload_id, out)
                               for _ in range(clients)))
        out["elapsed"] = [time.perf_counter() - t0]
        return out


def run(*, clients: int = 50, duration_s: float = 20.0, warmup_s: float = 2.0) -> dict[str, Any]:
    """Start the API, run the load, stop everything; return the measurements."""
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
        proc = subprocess.Popen([sys.executable, "-m", "pirqa.cli", "serve", "--host",
                                 "127.0.0.1", "--port", str(port), "--workers", "no"],
                                env=env, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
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
                                duration_s=duration_s, warmup_s=warmup_s))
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
        "clients": clients, "duration_s": round(elapsed, 2),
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
    result["meets_target"] = (result["errors"] == 0 and all(
        result[op]["p99_ms"] < TARGET_P99_S * 1000 for op in ("submit", "status")))
    return result


def markdown(result: dict[str, Any]) -> str:
    """The result as a BENCHMARKS.md section."""
    lines = [
        f"### API load ({result['clients']} concurrent clients, {result['duration_s']} s, "
        f"PostgreSQL, {result['broker']} broker, loopback)", "",
        "| operation | requests | per second | p50 (ms) | p99 (ms) | max (ms) |",
        "|---|---:|---:|---:|---:|---:|"]
    for op, label in (("submit", "submit `POST /v1/jobs`"), ("status", "status "
                                                                      "`GET /v1/jobs/{id}`")):
        r = result[op]
        lines.append(f"| {label} | {r['requests']} | {r['per_s']} | {r['p50_ms']} | "
                     f"{r['p99_ms']} | {r['max_ms']} |")
    lines += ["", f"Errors: {result['errors']}. Target (p99 < 100 ms, no errors): "
                  f"{'met' if result['meets_target'] else 'NOT met'}."]
    return "\n".join(lines) + "\n"


def main(out_path: str | os.PathLike | None = None, **kwargs: Any) -> dict[str, Any]:
    """Run the benchmark; write the JSON result to ``out_path`` if given; return it."""
    result = run(**kwargs)
    result["markdown"] = markdown(result)
    if out_path is not None:
        out = Path(out_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write the JSON result here")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of load")
    args = parser.parse_args()
    res = main(args.out, clients=args.clients, duration_s=args.duration)
    print(res["markdown"])
    sys.exit(0 if res["errors"] == 0 else 1)
