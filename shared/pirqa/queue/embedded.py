"""Worker processes on this machine: the ``celery worker`` command line, and the embedded
default's worker and beat children (``pirqa serve``).

The caller names each queue's Celery app module (the service's ``worker`` entry point): the
library does not know the services.
"""

from __future__ import annotations

import contextlib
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


class EmbeddedWorkers:
    """Worker (+ beat) child processes; :meth:`stop` ends them all."""

    def __init__(self, procs: list[subprocess.Popen], logs: list[Any]) -> None:
        self.procs = procs
        self._logs = logs

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def alive(self) -> bool:
        return all(p.poll() is None for p in self.procs)

    def stop(self, timeout: float = 15.0) -> None:
        stop_processes(self.procs, timeout=timeout)
        for f in self._logs:
            with contextlib.suppress(Exception):
                f.close()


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


def start_embedded_workers(settings: Settings, *, apps: Mapping[str, str],
                           loglevel: str = "INFO",
                           env: dict[str, str] | None = None) -> EmbeddedWorkers:
    """Start one worker per queue and one maintenance worker running beat; return a handle.

    ``apps`` maps each queue (and ``maintenance``) to its worker's entry-point module. The
    children get ``settings`` through ``PIRQA_*`` variables, so they see the same database,
    store and broker as the caller. Logs go to ``data_dir/logs``.
    """
    configure(settings)
    logs_dir = settings.data_dir / "logs"
    logs_dir.mkdir(parents=True, exist_ok=True)
    child_env = {**os.environ, **settings_env(settings), **(env or {})}
    if metrics.multiprocess_dir():
        child_env["PROMETHEUS_MULTIPROC_DIR"] = metrics.multiprocess_dir() or ""
    procs: list[subprocess.Popen] = []
    logs: list[Any] = []
    plan = [(q, [q], False) for q in QUEUES] + [(MAINTENANCE_QUEUE, [MAINTENANCE_QUEUE], True)]
    try:
        for name, queues, beat in plan:
            log_file = open(logs_dir / f"worker-{name}.log", "ab")  # noqa: SIM115
            logs.append(log_file)
            argv = worker_argv(queues, app=apps[name], hostname=f"{name}@embedded",
                               loglevel=loglevel, beat=beat,
                               schedule=str(settings.data_dir / "beat-schedule"))
            procs.append(subprocess.Popen(argv, env=child_env, stdout=log_file,
                                          stderr=subprocess.STDOUT, start_new_session=True))
    except Exception:
        stop_processes(procs, timeout=5)
        raise
    return EmbeddedWorkers(procs, logs)

