"""Real service processes for the integration tests: SeaweedFS S3, Celery workers, beat, API.

Nothing here is mocked: the S3 server is ``weed server -s3`` on loopback, the broker is the
machine's Redis (a database number locked for this test run), the database is a fresh
PostgreSQL database, and the workers are ``celery worker`` processes started the way
``pirqa worker`` starts them. Every process is stopped by its pid (process group) at teardown,
and dies with pytest when pytest itself is killed (:func:`spawn`: no teardown runs then).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

PG_ADMIN_URL = os.environ.get("PIRQA_TEST_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test")
REDIS_HOST, REDIS_PORT = "127.0.0.1", 6379
REPO = Path(__file__).resolve().parents[2]

# short periods so that a lost message or a dead worker costs seconds in the tests
FAST_JOBS_ENV = {
    "PIRQA_HEARTBEAT_INTERVAL_S": "1",
    "PIRQA_JOB_LOST_AFTER_S": "4",
    "PIRQA_RECONCILE_INTERVAL_S": "1",
    "PIRQA_JOB_MAX_ATTEMPTS": "3",
    "PIRQA_WEBHOOK_ALLOW_HOSTS": "127.0.0.1",  # the tests' webhook receivers
}


# ------------------------------------------------------------- processes die with pytest

_PR_SET_PDEATHSIG = 1
_LIBC = ctypes.CDLL(None, use_errno=True)  # loaded now: a forked child must not load libraries
# a Celery worker started here passes it on to its pool children and beat (the hooks of
# pirqa.queue.hooks: each dies with the worker's main process)
PARENT_PID_ENV = "PIRQA_DIE_WITH_PARENT"


def _die_with(parent: int) -> Callable[[], None]:
    def preexec() -> None:  # runs in the child between fork and exec: no allocation, no locks
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the prctl: die now
            os._exit(1)
    return preexec


def spawn(argv: list[str], **kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen`` for every process a test or fixture starts: its own process group
    (teardown SIGKILLs the group), and the kernel SIGKILLs it when pytest dies
    (``PR_SET_PDEATHSIG``, kept across exec), so a ``kill -9`` of pytest, which runs no
    teardown, leaves no worker or S3 server consuming the shared Redis and PostgreSQL
    (a killed suite run left two training workers and two SeaweedFS servers that broke the
    next run). Celery workers also get :data:`PARENT_PID_ENV`, so their pool children and
    beat die with them.

    The death signal fires when the *thread* that started the child ends, so only pytest's
    main thread may start processes (a thread pool's thread would take them with it).
    """
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("start test processes from pytest's main thread: a child dies with "
                           "the thread that started it (PR_SET_PDEATHSIG)")
    given = kwargs.pop("env", None)
    env = dict(os.environ if given is None else given)
    env[PARENT_PID_ENV] = str(os.getpid())
    return subprocess.Popen(argv, env=env, start_new_session=True,
                            preexec_fn=_die_with(os.getpid()), **kwargs)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(check: Callable[[], Any], *, timeout: float, interval: float = 0.1,
             what: str = "condition") -> Any:
    """Call ``check`` until it returns something truthy; fail the test after ``timeout``."""
    deadline = time.monotonic() + timeout
    last_exc: BaseException | None = None
    while time.monotonic() < deadline:
        try:
            value = check()
        except RuntimeError:  # a process died: no point in waiting
            raise
        except Exception as exc:  # the service may still be starting
            last_exc = exc
            value = None
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}"
                         + (f" (last error: {last_exc!r})" if last_exc else ""))


def stop_process(proc: subprocess.Popen, *, timeout: float = 10.0, group: bool = True) -> None:
    """SIGTERM the process, then SIGKILL (its group) after ``timeout``: SeaweedFS ignores
    SIGTERM a while, and a Celery worker stops its own pool on SIGTERM."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            proc.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=timeout)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        elif proc.poll() is None:
            proc.kill()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=5)


def children(pid: int) -> set[int]:
    """The pids of ``pid``'s children (every thread's), from /proc."""
    out: set[int] = set()
    for task in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(FileNotFoundError):
            out |= {int(k) for k in Path(f"/proc/{pid}/task/{task}/children").read_text().split()}
    return out


def descendants(pid: int) -> set[int]:
    """The pids of ``pid``'s children, their children, and so on."""
    found: set[int] = set()
    todo = [pid]
    while todo:
        try:
            kids = children(todo.pop())
        except FileNotFoundError:
            continue
        todo += sorted(kids - found)
        found |= kids
    return found


def running(pid: int) -> bool:
    """True if ``pid`` is a live process (not gone, not a zombie)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")


def stopped(pid: int) -> bool:
    """True if ``pid`` is stopped (SIGSTOP: a crash test's ``PIRQA_TEST_STOP_AT`` step)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except (FileNotFoundError, IndexError):
        return False


def processes_with_env(name: str, value: str) -> set[int]:
    """Pids of this user's processes started with ``name=value`` in their environment."""
    needle = f"{name}={value}".encode()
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


def kill9_alone(proc: subprocess.Popen, family: set[int], *, what: str,
                timeout: float = 30.0) -> float:
    """SIGKILL ``proc`` alone (not its group: what it started must die on its own), then wait
    until no pid of ``family`` runs; return how many seconds that took."""
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    wait_for(lambda: not any(running(p) for p in family), timeout=timeout, interval=0.2,
             what=what)
    return time.monotonic() - t0


def tail(path: Path, n: int = 60) -> str:
    with contextlib.suppress(OSError):
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    return ""


# ------------------------------------------------------------------------------------- S3


@dataclass
class S3Server:
    endpoint: str
    access_key: str
    secret_key: str
    bucket: str
    proc: subprocess.Popen
    log: Path

    def env(self) -> dict[str, str]:
        return {"PIRQA_S3_ENDPOINT": self.endpoint, "PIRQA_S3_ACCESS_KEY": self.access_key,
                "PIRQA_S3_SECRET_KEY": self.secret_key, "PIRQA_S3_BUCKET": self.bucket,
                "PIRQA_S3_SECURE": "false"}

    def client(self):
        from minio import Minio

        return Minio(self.endpoint, access_key=self.access_key, secret_key=self.secret_key,
                     secure=False)


def start_seaweedfs(root: Path) -> S3Server:
    """Start ``weed server`` with an S3 gateway on free loopback ports; wait until it serves."""
    weed = shutil.which("weed") or str(Path(sys.executable).with_name("weed"))
    root.mkdir(parents=True, exist_ok=True)
    access, secret = "pirqa" + uuid.uuid4().hex[:8], uuid.uuid4().hex
    config = root / "s3.json"
    config.write_text(json.dumps({"identities": [{
        "name": "pirqa", "credentials": [{"accessKey": access, "secretKey": secret}],
        "actions": ["Admin", "Read", "Write", "List", "Tagging"]}]}))
    # grpc ports default to port + 10000, which may not be free: give each one explicitly
    ports = {name: free_port() for name in (
        "master", "master_grpc", "volume", "volume_grpc", "filer", "filer_grpc", "s3", "s3_grpc")}
    data = root / "data"
    data.mkdir(exist_ok=True)
    log = root / "weed.log"
    argv = [weed, "server", "-ip=127.0.0.1", "-ip.bind=127.0.0.1", f"-dir={data}",
            f"-master.port={ports['master']}", f"-master.port.grpc={ports['master_grpc']}",
            f"-volume.port={ports['volume']}", f"-volume.port.grpc={ports['volume_grpc']}",
            "-filer", f"-filer.port={ports['filer']}", f"-filer.port.grpc={ports['filer_grpc']}",
            "-s3", f"-s3.port={ports['s3']}", f"-s3.port.grpc={ports['s3_grpc']}",
            "-s3.port.iceberg=0", "-s3.port.lance=0", f"-s3.config={config}",
            "-master.volumeSizeLimitMB=64", "-volume.max=0"]
    with open(log, "wb") as out:
        proc = spawn(argv, stdout=out, stderr=subprocess.STDOUT, cwd=root)
    server = S3Server(endpoint=f"127.0.0.1:{ports['s3']}", access_key=access, secret_key=secret,
                      bucket="pirqa-test", proc=proc, log=log)
    client = server.client()

    def ready() -> bool:
        if proc.poll() is not None:
            raise RuntimeError(f"weed exited with {proc.returncode}:\n{tail(log)}")
        if not client.bucket_exists(server.bucket):
            client.make_bucket(server.bucket)
        client.put_object(server.bucket, "ready", __import__("io").BytesIO(b"ok"), 2)
        return True

    try:
        wait_for(ready, timeout=60, interval=0.25, what="SeaweedFS S3")
    except BaseException:
        stop_process(proc, timeout=5)
        raise
    return server


# -------------------------------------------------------------------------------- Postgres


# a test database's name records the pid of the process that made it (pytest, a bench)
_DB_NAME = re.compile(r"^pirqa_[a-z]+(?:_[a-z]+)*_p([0-9]+)_[0-9a-f]{10}$")


def create_database(prefix: str = "pirqa_it") -> str:
    """Create an empty PostgreSQL database and return its URL.

    First the databases of test runs that died on this machine without their teardown (a
    ``kill -9`` of pytest) are dropped: their owner's pid no longer runs, and what used
    them died with it (:func:`spawn`)."""
    import psycopg

    name = f"{prefix}_p{os.getpid()}_{uuid.uuid4().hex[:10]}"
    assert _DB_NAME.match(name), name
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        for old in _dead_runs_databases(conn):
            with contextlib.suppress(psycopg.Error):
                conn.execute(f'DROP DATABASE IF EXISTS "{old}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')
    return PG_ADMIN_URL.rsplit("/", 1)[0] + f"/{name}"


def _dead_runs_databases(conn) -> list[str]:
    """Test databases whose owner (by the pid in the name) no longer runs; none unless the
    server is on this machine (a pid means nothing elsewhere)."""
    from urllib.parse import urlsplit

    if urlsplit(PG_ADMIN_URL).hostname not in ("127.0.0.1", "localhost", "::1"):
        return []
    names = [row[0] for row in conn.execute("SELECT datname FROM pg_database")]
    return [n for n in names if (m := _DB_NAME.match(n)) and not running(int(m.group(1)))]


def drop_database(url: str) -> None:
    import psycopg

    name = url.rsplit("/", 1)[1]
    with psycopg.connect(PG_ADMIN_URL, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@contextlib.contextmanager
def migrating(prefix: str, revision: str) -> Iterator[tuple[Callable[[], None], Any]]:
    """A fresh database migrated to ``revision``: yields (upgrade to head, an engine on it);
    both are gone afterwards. A migration's test writes the old rows, upgrades, reads."""
    from alembic import command

    from pirqa.db import alembic_config, make_engine

    url = create_database(prefix)
    engine = None
    try:
        command.upgrade(alembic_config(url), revision)
        engine = make_engine(url)
        yield (lambda: command.upgrade(alembic_config(url), "head")), engine
    finally:
        if engine is not None:
            engine.dispose()
        drop_database(url)


# ------------------------------------------------------------------------------------ Redis


def redis_up() -> bool:
    import redis

    try:
        return bool(redis.Redis(REDIS_HOST, REDIS_PORT, socket_connect_timeout=1).ping())
    except redis.RedisError:
        return False


LOCK_KEY = "pirqa:test-lock"
# replace the lock's value only if it is still the one read (a compare-and-set)
_TAKE_OVER = ("if redis.call('get', KEYS[1]) == ARGV[1] then "
              "redis.call('set', KEYS[1], ARGV[2], 'EX', ARGV[3]) return 1 end return 0")


def _lock_value(token: str) -> str:
    """The lock's value: the run's token and its owner (this host, pytest's pid)."""
    return f"{token}@{socket.gethostname()}:{os.getpid()}"


def _owner_gone(value: bytes | None) -> bool:
    """True if the lock names a process of this host that no longer runs (a test run killed
    with -9 ran no teardown: its lock would hold the database for the hour of its expiry).
    Values without an owner (older runs) are never taken over."""
    if not value:
        return False
    _token, _, owner = value.decode(errors="replace").partition("@")
    host, _, pid = owner.rpartition(":")
    return host == socket.gethostname() and pid.isdigit() and not running(int(pid))


def lock_redis_db(token: str, numbers: Iterable[int] = range(1, 16)) -> int:
    """Lock a Redis database number (1..15) for this test run; others keep theirs. A lock
    whose owner died on this host is taken over (its processes died with it: :func:`spawn`)."""
    import redis

    value = _lock_value(token)
    for n in numbers:
        client = redis.Redis(REDIS_HOST, REDIS_PORT, db=n)
        taken = client.set(LOCK_KEY, value, nx=True, ex=3600)
        if not taken:
            held = client.get(LOCK_KEY)
            taken = _owner_gone(held) and client.eval(_TAKE_OVER, 1, LOCK_KEY, held, value, 3600)
        if taken:
            client.flushdb()
            client.set(LOCK_KEY, value, ex=3600)
            return n
    raise RuntimeError("every Redis database 1..15 is locked by another test run")


def lock_token(n: int) -> str | None:
    """The token of the run that holds database ``n``, if any."""
    import redis

    value = redis.Redis(REDIS_HOST, REDIS_PORT, db=n).get(LOCK_KEY)
    return value.decode(errors="replace").partition("@")[0] if value else None


def unlock_redis_db(n: int, token: str) -> None:
    import redis

    with contextlib.suppress(redis.RedisError):
        client = redis.Redis(REDIS_HOST, REDIS_PORT, db=n)
        if lock_token(n) == token:
            client.flushdb()


def redis_server_command() -> list[str]:
    """The Redis start command of scripts/services.sh, word for word."""
    text = (REPO / "scripts" / "services.sh").read_text()
    start = text.index("redis-server")
    line = text[start:text.index("\n", text.index("--dir", start))]
    import shlex

    return shlex.split(line.replace("\\\n", " "))


def restart_redis(down_s: float = 1.0) -> None:
    """Stop the machine's Redis (it keeps nothing on disk) and start it with services.sh's
    command."""
    import redis

    with contextlib.suppress(redis.RedisError):
        redis.Redis(REDIS_HOST, REDIS_PORT).shutdown(nosave=True)
    wait_for(lambda: not redis_up(), timeout=10, what="Redis to stop")
    time.sleep(down_s)
    subprocess.run(redis_server_command(), check=True)
    wait_for(redis_up, timeout=20, what="Redis to start again")


# ---------------------------------------------------------------------------- the workers


@dataclass
class Proc:
    name: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | None = None

    def start(self, env: dict[str, str]) -> Proc:
        out = open(self.log, "ab")  # noqa: SIM115 - the child keeps it
        self.proc = spawn(self.argv, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        out.close()
        return self

    def kill9(self) -> None:
        """SIGKILL the worker and its pool children at once (a machine losing power)."""
        assert self.proc is not None
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, timeout=10)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class Stack:
    """The running services of one test session."""

    root: Path
    env: dict[str, str]
    s3: S3Server
    database_url: str
    broker_url: str
    procs: dict[str, Proc] = field(default_factory=dict)
    metrics_ports: dict[str, int] = field(default_factory=dict)
    api_url: str | None = None

    def settings(self):
        from pirqa.config import Settings

        return Settings.from_env(self.env)

    def worker(self, queue: str) -> Proc:
        """Start (or restart) the worker of ``queue`` and wait until it consumes."""
        return self.workers([queue])[0]

    def workers(self, queues: list[str]) -> list[Proc]:
        """Start (or restart) several workers at once and wait until all consume.

        Each keeps its ``/metrics`` port (``metrics_ports``) across restarts.
        """
        starts = {queue: self._launch(queue) for queue in queues}
        for queue, start in starts.items():
            wait_for(lambda q=queue, s=start: self._ready(q, s), timeout=90, interval=0.2,
                     what=f"the {queue} worker to start")
        return [self.procs[q] for q in queues]

    def _launch(self, queue: str) -> int:
        old = self.procs.get(queue)
        if old is not None:
            old.stop()
        port = self.metrics_ports.setdefault(queue, free_port())
        argv = [sys.executable, "-m", "pirqa.cli", "worker", "--queues", queue,
                "--hostname", f"{queue}-{uuid.uuid4().hex[:6]}@test", "--loglevel", "INFO"]
        if queue == "maintenance":
            argv = [sys.executable, "-m", "pirqa.cli", "beat", "--loglevel", "INFO"]
        argv += ["--metrics-port", str(port)]
        start = self.log_size(queue)
        self.procs[queue] = Proc(queue, argv, self.root / f"{queue}.log").start(self.env)
        return start

    def log_size(self, name: str) -> int:
        path = self.root / f"{name}.log"
        return path.stat().st_size if path.exists() else 0

    def _ready(self, queue: str, start: int) -> bool:
        proc = self.procs[queue]
        if not proc.alive():
            raise RuntimeError(f"the {queue} worker exited:\n{tail(proc.log)}")
        with open(proc.log, "rb") as f:
            f.seek(start)
            return b" ready." in f.read()

    def stop_all(self) -> None:
        running = [p.proc for p in self.procs.values() if p.alive()]
        for proc in running:  # all at once: each warm shutdown takes a moment
            with contextlib.suppress(ProcessLookupError):
                proc.terminate()
        for proc in running:
            stop_process(proc, timeout=10)


def run_env(root: Path, s3: S3Server, database_url: str, broker_url: str) -> dict[str, str]:
    # each worker gets its own multiprocess metrics folder from `pirqa worker` (as in a
    # container of its own), so each /metrics shows that worker only
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("PIRQA_") and k != "PROMETHEUS_MULTIPROC_DIR"}
    env.update(s3.env())
    env.update(FAST_JOBS_ENV)
    env.update({
        "PIRQA_DATA_DIR": str(root / "var"),
        "PIRQA_DATABASE_URL": database_url,
        "PIRQA_BROKER_URL": broker_url,
        "PIRQA_SECRET_KEY": "integration-secret",
        "PIRQA_PART_SIZE": str(5 * 1024 * 1024),
        "PYTHONUNBUFFERED": "1",
    })
    return env


@pytest.fixture(scope="session")
def seaweed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    """A real SeaweedFS S3 server on loopback for the whole session."""
    server = start_seaweedfs(tmp_path_factory.mktemp("seaweed"))
    yield server
    stop_process(server.proc, timeout=2)  # it ignores SIGTERM for a long while


@pytest.fixture(scope="session")
def redis_db() -> Iterator[int]:
    """A Redis database number of the machine's Redis, locked for this test run."""
    if not redis_up():
        subprocess.run(["bash", str(REPO / "scripts" / "services.sh")], check=True)
    token = uuid.uuid4().hex
    n = lock_redis_db(token)
    yield n
    if not redis_up():
        subprocess.run(redis_server_command(), check=False)
    unlock_redis_db(n, token)


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory, seaweed: S3Server,
          redis_db: int) -> Iterator[Stack]:
    """Postgres database + S3 + Redis broker + one Celery worker per queue + beat."""
    from pirqa.db import init_db

    root = tmp_path_factory.mktemp("stack")
    database_url = create_database()
    init_db(database_url)
    broker_url = f"redis://{REDIS_HOST}:{REDIS_PORT}/{redis_db}"
    s = Stack(root=root, env=run_env(root, seaweed, database_url, broker_url), s3=seaweed,
              database_url=database_url, broker_url=broker_url)
    try:
        s.workers(["projection", "inference", "training", "maintenance"])
        yield s
    finally:
        s.stop_all()
        drop_database(database_url)


def admin(stack: Stack, *args: str) -> str:
    """Run ``pirqa admin ARGS`` on the stack's database; its last line (a key, an id)."""
    out = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", *args], env=stack.env,
                         capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip().splitlines()[-1]


def member_key(stack: Stack, team: str) -> str:
    """A new team on the stack and a member's key of it."""
    admin(stack, "create-team", team)
    return admin(stack, "create-key", "--team", team, "--role", "member")


# ------------------------------------------------------------------------- input data


def wall_cloud(*, length: float = 4.0, height: float = 1.5, thickness: float = 0.5,
               step: float = 0.03, seed: int = 0,
               origin: tuple[float, float, float] = (500000.0, 8600000.0, 3200.0)):
    """A straight free-standing wall: both faces and the top, jittered, coloured by height.

    Returns the cloud and the GeoJSON footprint (its centre line, in the cloud's CRS).
    """
    import numpy as np

    from pirqa.cloud import PointCloud

    rng = np.random.default_rng(seed)
    s = np.arange(0.0, length + 1e-9, step)
    z = np.arange(0.0, height + 1e-9, step)
    w = np.arange(-thickness / 2, thickness / 2 + 1e-9, step)
    faces = [np.column_stack([ss.ravel(), np.full(ss.size, side * thickness / 2), zz.ravel()])
             for side in (-1.0, 1.0) for ss, zz in [np.meshgrid(s, z)]]
    ss, ww = np.meshgrid(s, w)
    top = np.column_stack([ss.ravel(), ww.ravel(), np.full(ss.size, height)])
    local = np.concatenate([*faces, top])
    local += rng.uniform(-step / 4, step / 4, size=local.shape)
    colors = np.clip(np.column_stack([0.5 + 0.3 * local[:, 2] / height,
                                      0.4 + 0.1 * np.sin(local[:, 0] * 3), 0.3 + 0 * local[:, 0]]),
                     0, 1)
    cloud = PointCloud(xyz=local.astype(np.float32), origin=np.asarray(origin), colors=colors,
                       crs="EPSG:32718")
    coords = [[origin[0], origin[1]], [origin[0] + length, origin[1]]]
    footprint = {"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"expected_height_m": height},
        "geometry": {"type": "LineString", "coordinates": coords}}]}
    return cloud, footprint


def write_wall(path: Path, **kwargs: Any) -> dict:
    """Write :func:`wall_cloud` to ``path`` (format by extension); return the footprint."""
    from pirqa.io import write_cloud

    cloud, footprint = wall_cloud(**kwargs)
    write_cloud(path, cloud)
    return footprint


@dataclass
class Seeded:
    team_id: str
    site_id: str
    structure_id: str
    upload_id: str
    upload_key: str


def seed_projection_input(stack: Stack, cloud_path: Path, footprint: dict, *,
                          team_name: str | None = None) -> Seeded:
    """Rows a projection job needs (team, site, structure, committed upload), written straight
    to the database, with the cloud put in the S3 server — for worker-level tests."""
    from sqlalchemy.orm import Session

    from pirqa.db import Site, Structure, Team, Upload, make_engine, new_id
    from pirqa.storage import sha256_file, store_from_settings, upload_key

    settings = stack.settings()
    store = store_from_settings(settings)
    engine = make_engine(settings.database_url)
    try:
        with Session(engine) as session:
            team = Team(name=team_name or f"team-{uuid.uuid4().hex[:8]}")
            session.add(team)
            session.flush()
            site = Site(team_id=team.id, name="site", crs="EPSG:32718", crs_epsg=32718,
                        crs_wkt="")
            session.add(site)
            session.flush()
            structure = Structure(team_id=team.id, site_id=site.id, name="wall",
                                  footprint=footprint)
            session.add(structure)
            upload_id = new_id()
            key = upload_key(team.id, upload_id, cloud_path.name)
            store.put_file(key, cloud_path)
            size = cloud_path.stat().st_size
            upload = Upload(id=upload_id, team_id=team.id, filename=cloud_path.name,
                            size_bytes=size, sha256=sha256_file(cloud_path), part_size=size,
                            state="committed", object_key=key)
            session.add(upload)
            session.commit()
            return Seeded(team.id, site.id, structure.id, upload_id, key)
    finally:
        engine.dispose()


# ------------------------------------------------------------------------------ the API


def start_api(env: dict[str, str], log: Path, *, workers: str = "no") -> tuple[Proc, str]:
    """Run ``pirqa serve`` (uvicorn) in a subprocess on a free port; wait for /healthz."""
    import httpx

    port = free_port()
    argv = [sys.executable, "-m", "pirqa.cli", "serve", "--host", "127.0.0.1", "--port",
            str(port), "--workers", workers]
    proc = Proc("api", argv, log).start(env)
    url = f"http://127.0.0.1:{port}"

    def healthy() -> bool:
        if not proc.alive():
            raise RuntimeError(f"the API exited:\n{tail(log)}")
        return httpx.get(url + "/healthz", timeout=2).status_code == 200

    try:
        wait_for(healthy, timeout=60, interval=0.25, what="the API to answer /healthz")
    except BaseException:
        proc.stop()
        raise
    return proc, url


@pytest.fixture(scope="session")
def live_api(stack: Stack) -> Iterator[str]:
    """``pirqa serve`` over the stack's database, S3 server and broker; yields its URL."""
    proc, url = start_api(stack.env, stack.root / "api.log")
    stack.procs["api"] = proc
    stack.api_url = url
    yield url
    proc.stop()
