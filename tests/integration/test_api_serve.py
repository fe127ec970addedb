"""``pirqa serve`` on the embedded default: migrates, serves, starts the workers, stops them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fixtures_services import free_port, stop_process, wait_for

pytestmark = pytest.mark.integration


def _processes_with(data_dir: Path) -> set[int]:
    """Pids of processes started with PIRQA_DATA_DIR=data_dir (the server and its workers)."""
    needle = f"PIRQA_DATA_DIR={data_dir}".encode()
    found = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                environ = Path("/proc", entry, "environ").read_bytes()
            except OSError:
                continue
            if needle in environ.split(b"\0"):
                found.add(int(entry))
    return found


def test_serve_embedded_starts_and_stops_its_workers(tmp_path: Path) -> None:
    data_dir = tmp_path / "var"
    env = {**os.environ, "PIRQA_DATA_DIR": str(data_dir)}
    for name in list(env):
        if name.startswith("PIRQA_") and name != "PIRQA_DATA_DIR":
            del env[name]  # nothing configured: the embedded default
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pirqa.cli", "serve", "--host", "127.0.0.1",
                             "--port", str(port)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        def healthy() -> bool:
            if proc.poll() is not None:
                raise AssertionError(proc.stdout.read().decode())
            try:
                return httpx.get(f"{base}/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(healthy, timeout=90, interval=0.3, what="pirqa serve")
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
