"""``pirqa serve`` on the embedded default: migrates, serves, starts the workers, stops them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import fixtures_services as fx
import httpx
import pytest
from fixtures_services import free_port, processes_with_env, spawn, stop_process, wait_for

pytestmark = pytest.mark.integration


def _processes_with(data_dir: Path) -> set[int]:
    """The server and its workers: the processes started with PIRQA_DATA_DIR=data_dir."""
    return processes_with_env("PIRQA_DATA_DIR", str(data_dir))


def _wait_healthy(proc: subprocess.Popen, base: str, *, what: str) -> None:
    """Wait for /healthz to answer 200; fail with the server's output if it exits first."""
    def healthy() -> bool:
        if proc.poll() is not None:
            raise AssertionError(proc.stdout.read().decode())
        try:
            return httpx.get(f"{base}/healthz", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(healthy, timeout=90, interval=0.3, what=what)


def test_serve_embedded_starts_and_stops_its_workers(tmp_path: Path) -> None:
    data_dir = tmp_path / "var"
    env = {**os.environ, "PIRQA_DATA_DIR": str(data_dir)}
    for name in list(env):
        if name.startswith("PIRQA_") and name != "PIRQA_DATA_DIR":
            del env[name]  # nothing configured: the embedded default
    port = free_port()
    proc = spawn([sys.executable, "-m", "pirqa.cli", "serve", "--host", "127.0.0.1",
                  "--port", str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(proc, base, what="pirqa serve")
        assert (data_dir / "pirqa.db").exists()  # migrated SQLite
        subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", "create-team", "t"],
                       env=env, capture_output=True, text=True, check=True)
        key = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", "create-key",
                              "--team", "t", "--role", "member"], env=env, capture_output=True,
                             text=True, check=True).stdout.strip().splitlines()[-1]
        r = httpx.post(f"{base}/v1/sites", headers={"Authorization": f"Bearer {key}"},
                       json={"name": "s", "crs": "EPSG:32718"})
        assert r.status_code == 201
        assert httpx.get(f"{base}/openapi.json").json()["info"]["title"] == "Pirqa"
        metrics = httpx.get(f"{base}/metrics")
        assert metrics.status_code == 200 and 'route="/v1/sites"' in metrics.text
        # the embedded workers are running beside it
        wait_for(lambda: len(_processes_with(data_dir) - {proc.pid}) >= 2, timeout=60,
                 interval=0.5, what="embedded workers")
        workers = _processes_with(data_dir) - {proc.pid}
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        time.sleep(0.5)
        assert not (_processes_with(data_dir) & workers), "workers outlived pirqa serve"
    finally:
        if proc.poll() is None:
            stop_process(proc, timeout=10)


def test_serve_runs_several_api_processes_on_postgres(tmp_path: Path, pg_url: str,
                                                      make_team) -> None:
    """``--api-workers 2``: two processes behind one port, one /metrics adding both up."""
    data_dir = tmp_path / "var"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update({"PIRQA_DATA_DIR": str(data_dir), "PIRQA_DATABASE_URL": pg_url})
    team = make_team(roles=("member",))
    port = free_port()
    proc = spawn([sys.executable, "-m", "pirqa.cli", "serve", "--host", "127.0.0.1",
                  "--port", str(port), "--workers", "no", "--api-workers", "2"],
                 env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(proc, base, what="pirqa serve --api-workers 2")
        children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
                    .read_text().split()
                    if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(children) == 2, children  # uvicorn's two worker processes
        headers = {"Authorization": f"Bearer {team.keys['member']}"}
        n = 30  # new connections each time: the kernel spreads them over both processes
        for _ in range(n):
            r = httpx.post(f"{base}/v1/sites", headers=headers,
                           json={"name": "s", "crs": "EPSG:32718"})
            assert r.status_code == 201, r.text
            assert r.headers["server-timing"].startswith("app;dur=")
        text = httpx.get(f"{base}/metrics").text
        line = next(ln for ln in text.splitlines() if ln.startswith("pirqa_http_requests_total")
                    and 'route="/v1/sites"' in ln and 'method="POST"' in ln)
        assert float(line.rsplit(" ", 1)[1]) == n  # both processes' counts, added up
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        for pid in children:
            assert not Path(f"/proc/{pid}").exists() or \
                "zombie" in Path(f"/proc/{pid}/status").read_text()
    finally:
        if proc.poll() is None:
            stop_process(proc, timeout=10)


def test_kill9_of_serve_with_several_api_processes_leaves_none_answering(
        tmp_path: Path, pg_url: str) -> None:
    """uvicorn's worker processes outlived a ``kill -9`` of ``pirqa serve --api-workers 2``
    and went on answering on its port; now each dies with it."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update({"PIRQA_DATA_DIR": str(tmp_path / "var"), "PIRQA_DATABASE_URL": pg_url})
    port = free_port()
    proc = spawn([sys.executable, "-m", "pirqa.cli", "serve", "--host", "127.0.0.1",
                  "--port", str(port), "--workers", "no", "--api-workers", "2"],
                 env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    family: set[int] = set()
    try:
        _wait_healthy(proc, base, what="pirqa serve --api-workers 2")
        wait_for(lambda: len(fx.children(proc.pid)) >= 2, timeout=30, what="two API processes")
        family = fx.descendants(proc.pid)
        took = fx.kill9_alone(proc, family, what="the API processes to die with pirqa serve")
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{base}/healthz", timeout=3)
        print(f"kill -9 of pirqa serve --api-workers 2: {len(family)} descendants, all gone "
              f"in {took:.1f} s")
    finally:
        for pid in family:  # only what this test started
            if fx.running(pid):
                os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            stop_process(proc, timeout=10)


def test_serve_refuses_several_api_processes_on_sqlite(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env["PIRQA_DATA_DIR"] = str(tmp_path / "var")
    done = subprocess.run([sys.executable, "-m", "pirqa.cli", "serve", "--api-workers", "2"],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "several API processes need PostgreSQL" in done.stderr
