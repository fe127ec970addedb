"""Worker processes on this machine: the ``celery worker`` command line, and the embedded
default's worker and beat children (``pirqa serve``).

The caller names each queue's Celery app module (the service's ``worker`` entry point): the
library does not know the services.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from typing import Any

from pirqa import metrics
from pirqa.config import Settings
from pirqa.queue.app import MAINTENANCE_QUEUE, QUEUES, configure, settings_env

log = logging.getLogger("pirqa.queue")


def worker_argv(queues: list[str] | tuple[str, ...], *, app: str, concurrency: int = 1,
                hostname: str | None = None, loglevel: str = "INFO", beat: bool = False,
                metrics_port: int = 0, schedule: str | None = None,
                pool: str | None = None, include: tuple[str, ...] = ()) -> list[str]:
    """The ``celery worker`` command line for ``queues`` (used by ``pirqa worker``).

    ``app`` is the module of the worker's entry point, which configures the Celery app and
    imports the task modules the worker runs; ``include`` adds more such modules (another
    queue's entry point, when one worker consumes several queues).
    """
    argv = [sys.executable, "-m", "celery", "-A", app, "worker",
            "-Q", ",".join(queues), "--concurrency", str(concurrency),
            "--loglevel", loglevel, "--without-gossip", "--without-mingle",
            "--without-heartbeat"]
    if hostname:
        argv += ["--hostname", hostname]
    if beat:
        argv += ["--beat"]
        if schedule:
            argv += ["--schedule", schedule]
    if metrics_port:
        argv += ["--metrics-port", str(metrics_port)]
    if pool:
        argv += ["--pool", pool]
    if include:
        argv += ["--include", ",".join(include)]
    return argv


# the environment variable that asks a worker process to die with its parent (see
# :func:`die_with_parent`); its value is the parent's pid
PARENT_PID_ENV = "PIRQA_DIE_WITH_PARENT"
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask Linux to SIGKILL this process when its parent dies (``PR_SET_PDEATHSIG``).

    ``pirqa serve`` killed with -9 left its workers and beat running (after a restart two
    beats ran). The embedded worker's main process calls this on start (its parent:
    ``pirqa serve``), and so do its pool children and its beat (their parent: the worker's
    main process), so a kill -9 anywhere above takes everything below with it. If the
    parent is gone already when this runs, the process exits at once. Elsewhere than
    Linux it does nothing.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


class EmbeddedWorkers:
    """Worker (+ beat) child processes, supervised: a child that dies is started again after
    a back-off (1 s, doubling to :attr:`MAX_BACKOFF_S`, back to 1 s once it ran a minute);
    :meth:`stop` ends them all."""

    MAX_BACKOFF_S = 60.0
    HEALTHY_AFTER_S = 60.0

    def __init__(self, procs: list[subprocess.Popen], logs: list[Any],
                 spawn: Any = None, lock: Any = None, poll_s: float = 0.5) -> None:
        import threading

        self.procs = procs
        self._logs = logs
        self._spawn = spawn  # index -> new Popen for that child
        self._lock_file = lock
        self._started = [time.monotonic()] * len(procs)
        self._backoff = [1.0] * len(procs)
        self._due: list[float | None] = [None] * len(procs)
        self.restarts = [0] * len(procs)
        self._stopping = threading.Event()
        self._guard = threading.Lock()
        self._poll_s = poll_s
        self._thread: threading.Thread | None = None
        if spawn is not None:
            self._thread = threading.Thread(target=self._supervise, name="pirqa-supervisor",
                                            daemon=True)
            self._thread.start()

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.procs)

    def _supervise(self) -> None:
        while not self._stopping.wait(self._poll_s):
            with self._guard:
                for i, proc in enumerate(self.procs):
                    self._check(i, proc)

    def _check(self, i: int, proc: subprocess.Popen) -> None:
        now = time.monotonic()
        if proc.poll() is None:  # poll() also reaps a dead child: no zombie stays
            if now - self._started[i] > self.HEALTHY_AFTER_S:
                self._backoff[i] = 1.0
            return
        if self._due[i] is None:
            self._due[i] = now + self._backoff[i]
            log.warning("embedded worker %s exited with %s; starting it again in %.0f s",
                        proc.args[-1] if isinstance(proc.args, list) else proc.pid,
                        proc.returncode, self._backoff[i])
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)  # its pool children, if any survived
            return
        due = self._due[i]
        if (due is not None and now < due) or self._stopping.is_set():
            return
        try:
            self.procs[i] = self._spawn(i)
        except OSError:
            log.exception("could not start embedded worker %d again", i)
            self._due[i] = now + self._backoff[i]
            return
        self.restarts[i] += 1
        self._started[i] = now
        self._due[i] = None
        self._backoff[i] = min(self._backoff[i] * 2, self.MAX_BACKOFF_S)

    def stop(self, timeout: float = 15.0) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._guard:
            stop_processes(self.procs, timeout=timeout)
        for f in self._logs:
            with contextlib.suppress(Exception):
                f.close()
        if self._lock_file is not None:
            with contextlib.suppress(Exception):
                self._lock_file.close()  # releases the flock


def stop_processes(procs: list[subprocess.Popen], *, timeout: float = 15.0) -> None:
    """SIGTERM each process (a Celery warm shutdown: it stops its own pool), then SIGKILL
    each process group after ``timeout`` seconds."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
    for p in procs:
        # the group too: prefork children outlive a killed parent
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=5)


def sweep_work_folders(data_dir: Any) -> int:
    """Delete every ``data_dir/work/job-*`` folder (attempts that crashed leave theirs);
    call it only while no worker of this data folder runs. Return how many."""
    import shutil
    from pathlib import Path

    root = Path(data_dir) / "work"
    swept = 0
    for folder in root.glob("job-*") if root.is_dir() else ():
        shutil.rmtree(folder, ignore_errors=True)
        swept += 1
    return swept


def _lock_data_dir(data_dir: Any) -> Any:
    """Hold ``data_dir/embedded-workers.lock`` for as long as this process lives (the kernel
    drops it at any exit, kill -9 included): one set of embedded workers, hence one beat, per
    data folder."""
    import fcntl

    from pirqa.errors import PirqaInputError

    path = data_dir / "embedded-workers.lock"
    f = open(path, "a+")  # noqa: SIM115 - held until stop()
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise PirqaInputError(f"the embedded workers of {data_dir} run already (pid {holder}); "
                              "stop that pirqa serve first, or run this one with --workers no",
                              source="data_dir") from None
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    return f


def start_embedded_workers(settings: Settings, *, apps: Mapping[str, str],
                           loglevel: str = "INFO",
                           env: dict[str, str] | None = None) -> EmbeddedWorkers:
    """Start one worker per queue and one maintenance worker running beat; return a handle.

    ``apps`` maps each queue (and ``maintenance``) to its worker's entry-point module. The
    children get ``settings`` through ``PIRQA_*`` variables, so they see the same database,
    store and broker as the caller. Logs go to ``data_dir/logs``. The children die with this
    process (:func:`die_with_parent`) and are started again when they die; one process per
    data folder runs them (a lock file), and the work folders crashed attempts left behind
    are swept first.
    """
    configure(settings)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    lock = _lock_data_dir(settings.data_dir)
    swept = sweep_work_folders(settings.data_dir)
    if swept:
        log.info("swept %d work folders of crashed attempts", swept)
    logs_dir = settings.data_dir / "logs"
    logs_dir.mkdir(parents=True, exist_ok=True)
    child_env = {**os.environ, **settings_env(settings), **(env or {}),
                 PARENT_PID_ENV: str(os.getpid())}
    if metrics.multiprocess_dir():
        child_env["PROMETHEUS_MULTIPROC_DIR"] = metrics.multiprocess_dir() or ""
    procs: list[subprocess.Popen] = []
    logs: list[Any] = []
    plan = [(q, [q], False) for q in QUEUES] + [(MAINTENANCE_QUEUE, [MAINTENANCE_QUEUE], True)]

    def spawn(i: int) -> subprocess.Popen:
        name, queues, beat = plan[i]
        argv = worker_argv(queues, app=apps[name], hostname=f"{name}@embedded",
                           loglevel=loglevel, beat=beat,
                           schedule=str(settings.data_dir / "beat-schedule"))
        return subprocess.Popen(argv, env=child_env, stdout=logs[i],
                                stderr=subprocess.STDOUT, start_new_session=True)

    try:
        for i, (name, _queues, _beat) in enumerate(plan):
            logs.append(open(logs_dir / f"worker-{name}.log", "ab"))  # noqa: SIM115
            procs.append(spawn(i))
    except Exception:
        stop_processes(procs, timeout=5)
        lock.close()
        raise
    return EmbeddedWorkers(procs, logs, spawn=spawn, lock=lock)
