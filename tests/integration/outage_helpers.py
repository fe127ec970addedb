"""What the outage tests break and mend: a SeaweedFS of their own that stops and starts again
on the same ports and data, and a PostgreSQL restart under a file lock."""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import psycopg
from fixtures_services import PG_ADMIN_URL, S3Server, free_port, spawn, stop_process, tail, wait_for

# every outage test of every session on this machine takes this lock, so that two of them
# never break the same service at once
OUTAGE_LOCK = Path("/tmp/pirqa-outage.lock")


@contextlib.contextmanager
def outage_lock() -> Iterator[None]:
    with open(OUTAGE_LOCK, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


class RestartableSeaweed:
    """``weed server -s3`` on fixed loopback ports, so that :meth:`start` after :meth:`stop`
    brings the same endpoint back with the same data."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.access, self.secret = "pirqa" + uuid.uuid4().hex[:8], uuid.uuid4().hex
        self.config = root / "s3.json"
        self.config.write_text(json.dumps({"identities": [{
            "name": "pirqa", "credentials": [{"accessKey": self.access,
                                              "secretKey": self.secret}],
            "actions": ["Admin", "Read", "Write", "List", "Tagging"]}]}))
        self.ports = {name: free_port() for name in (
            "master", "master_grpc", "volume", "volume_grpc", "filer", "filer_grpc", "s3",
            "s3_grpc")}
        (root / "data").mkdir(exist_ok=True)
        self.log = root / "weed.log"
        self.server = S3Server(endpoint=f"127.0.0.1:{self.ports['s3']}", access_key=self.access,
                               secret_key=self.secret, bucket="pirqa-outage", proc=None,
                               log=self.log)

    def argv(self) -> list[str]:
        weed = shutil.which("weed") or str(Path(sys.executable).with_name("weed"))
        p = self.ports
        return [weed, "server", "-ip=127.0.0.1", "-ip.bind=127.0.0.1",
                f"-dir={self.root / 'data'}", f"-master.port={p['master']}",
                f"-master.port.grpc={p['master_grpc']}", f"-volume.port={p['volume']}",
                f"-volume.port.grpc={p['volume_grpc']}", "-filer",
                f"-filer.port={p['filer']}", f"-filer.port.grpc={p['filer_grpc']}", "-s3",
                f"-s3.port={p['s3']}", f"-s3.port.grpc={p['s3_grpc']}", "-s3.port.iceberg=0",
                "-s3.port.lance=0", f"-s3.config={self.config}",
                "-master.volumeSizeLimitMB=64", "-volume.max=0"]

    def start(self, timeout: float = 90) -> None:
        with open(self.log, "ab") as out:
            proc = spawn(self.argv(), stdout=out, stderr=subprocess.STDOUT, cwd=self.root)
        self.server.proc = proc
        client = self.server.client()

        def ready() -> bool:
            if proc.poll() is not None:
                raise RuntimeError(f"weed exited with {proc.returncode}:\n{tail(self.log)}")
            if not client.bucket_exists(self.server.bucket):
                client.make_bucket(self.server.bucket)
            client.put_object(self.server.bucket, "ready", io.BytesIO(b"ok"), 2)
            return True

        wait_for(ready, timeout=timeout, interval=0.25, what="SeaweedFS S3")

    def stop(self) -> None:
        if self.server.proc is not None:
            stop_process(self.server.proc, timeout=3)
            self.server.proc = None

    def alive(self) -> bool:
        return self.server.proc is not None and self.server.proc.poll() is None


def pg_started_at() -> str:
    with psycopg.connect(PG_ADMIN_URL, connect_timeout=5) as conn:
        return str(conn.execute("SELECT pg_postmaster_start_time()").fetchone()[0])


def pg_up() -> bool:
    return subprocess.run(["pg_isready", "-h", "127.0.0.1", "-p", "5432", "-q"]).returncode == 0


def restart_postgres(down_s: float = 1.0) -> None:
    """Stop the machine's PostgreSQL (fast: open connections are cut) and start it again;
    it is started again whatever happens. Callers hold :func:`outage_lock`."""
    version = sorted(p.name for p in Path("/etc/postgresql").iterdir())[0]
    ctl = ["pg_ctlcluster", "--skip-systemctl-redirect", version, "main"]
    try:
        subprocess.run([*ctl, "stop"], check=True, timeout=60)  # fast mode: cuts connections
        time.sleep(down_s)
    finally:
        subprocess.run([*ctl, "start"], check=False, timeout=60)
        wait_for(pg_up, timeout=60, interval=0.2, what="PostgreSQL to start again")
