"""The one Celery app of every Pirqa worker: its configuration and per-process resources.

Queues: ``projection``, ``inference`` (one task per GPU), ``training`` and ``maintenance`` (the
reconciler and other beat entries, consumed by the process that also runs beat, so that no long
job can hold it up). Tasks are routed by name: ``pirqa.<queue>.<task>``.

The library names no service: each worker's entry point (``services/<name>/worker.py``) imports
the task modules it runs and calls :func:`configure`; nothing here configures on import.

With an empty ``broker_url`` the *embedded* broker is used: kombu's ``filesystem://`` transport
with folders under ``data_dir/broker``, which needs no server.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from celery import Celery, Task

from pirqa.config import Settings, env_text, get_settings
from pirqa.params import JOB_KINDS

log = logging.getLogger("pirqa.queue")

QUEUES = ("projection", "inference", "training")
MAINTENANCE_QUEUE = "maintenance"
ALL_QUEUES = (*QUEUES, MAINTENANCE_QUEUE)
# queues whose tasks hold a GPU: one task per GPU, so one worker process per GPU
GPU_QUEUES = ("inference", "training")

# the task that runs each job kind (task names, routed by their queue; no module named)
JOB_TASKS: dict[str, str] = dict(zip(JOB_KINDS, ("pirqa.projection.project",
                                                 "pirqa.inference.complete",
                                                 "pirqa.training.train",
                                                 "pirqa.projection.index"), strict=True))
# the projector renders a committed upload's top-down preview (pirqa.worker.preview)
PREVIEW_TASK = "pirqa.projection.preview"
RECONCILE_TASK = "pirqa.maintenance.reconcile"
# services.trainer: submits a fine-tuning job per team with enough new structures
TRAIN_SCHEDULE_TASK = "pirqa.maintenance.schedule_training"
PING_TASKS = {q: f"pirqa.{q}.ping" for q in ALL_QUEUES}


# Redis stores a message with priority n > 0 under "<queue>\x06\x16<n>"
_REDIS_PRIORITY_SEP = "\x06\x16"
_REDIS_PRIORITY_STEPS = (0, 3, 6, 9)


# ---------------------------------------------------------------------------------------------
# configuration


def broker_folders(settings: Settings) -> dict[str, Path]:
    """Folders of the embedded filesystem broker."""
    root = settings.data_dir / "broker"
    return {"queue": root / "queue", "processed": root / "processed",
            "control": root / "control", "results": root / "results"}


def celery_config(settings: Settings) -> dict[str, Any]:
    """Return the Celery configuration for ``settings`` (pure; no connection is made)."""
    routes = {f"pirqa.{q}.*": {"queue": q} for q in ALL_QUEUES}
    conf: dict[str, Any] = {
        "task_routes": routes,
        "task_default_queue": "projection",
        "task_create_missing_queues": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "task_acks_on_failure_or_timeout": True,
        "worker_prefetch_multiplier": 1,
        "task_soft_time_limit": settings.task_soft_time_limit_s,
        "task_time_limit": settings.task_time_limit_s,
        "task_ignore_result": True,
        "task_serializer": "json",
        "accept_content": ["json"],
        "result_serializer": "json",
        "result_expires": 3600,
        "task_track_started": False,
        "worker_send_task_events": False,
        "broker_connection_retry_on_startup": True,
        "broker_connection_max_retries": None,
        "broker_channel_error_retry": True,
        "timezone": "UTC",
        "enable_utc": True,
        "beat_schedule": {
            "reconcile-jobs": {
                "task": RECONCILE_TASK,
                "schedule": float(settings.reconcile_interval_s),
                # a reconcile that waited longer than two periods is pointless: drop it
                "options": {"queue": MAINTENANCE_QUEUE,
                            "expires": max(2.0, 2.0 * settings.reconcile_interval_s)},
            },
            "schedule-training": {
                "task": TRAIN_SCHEDULE_TASK,
                "schedule": float(settings.train_schedule_interval_s),
                "options": {"queue": MAINTENANCE_QUEUE, "expires": 600.0},
            },
            "retention": {  # stale uploads, orphaned multipart uploads and objects
                "task": "pirqa.maintenance.retention",
                "schedule": float(settings.retention_interval_s),
                "options": {"queue": MAINTENANCE_QUEUE, "expires": 600.0},
            },
        },
        "beat_schedule_filename": str(settings.data_dir / "beat-schedule"),
    }
    if settings.embedded_broker:
        folders = broker_folders(settings)
        conf.update({
            "broker_url": "filesystem://",
            "broker_transport_options": {
                "data_folder_in": str(folders["queue"]),
                "data_folder_out": str(folders["queue"]),
                "control_folder": str(folders["control"]),
                # a rename inside one folder tree is atomic, so two workers never both read
                # a message; the reconciler prunes old processed files
                "store_processed": True,
                "processed_folder": str(folders["processed"]),
            },
            "result_backend": f"file://{folders['results']}",
            "broker_pool_limit": 10,
        })
    else:
        conf.update({
            "broker_url": settings.broker_url,
            "result_backend": settings.broker_url,
            "broker_transport_options": {
                # longer than the longest job, or Redis hands a running job to a second worker
                "visibility_timeout": settings.visibility_timeout_s,
                "socket_timeout": 10,
                "socket_connect_timeout": 5,
                "retry_on_timeout": True,
                "health_check_interval": 10,
            },
            "result_backend_transport_options": {
                "socket_timeout": 10, "socket_connect_timeout": 5, "retry_on_timeout": True},
            "redis_socket_timeout": 10,
            "redis_socket_connect_timeout": 5,
            "redis_retry_on_timeout": True,
        })
    return conf


def settings_env(settings: Settings) -> dict[str, str]:
    """Return the ``PIRQA_*`` variables that rebuild ``settings`` in a child process."""
    return {f"PIRQA_{f.name.upper()}": env_text(getattr(settings, f.name))
            for f in dataclasses.fields(settings)}


app = Celery("pirqa", set_as_current=True)
celery_app = app
_settings: Settings | None = None


def configure(settings: Settings) -> Celery:
    """(Re)configure the process's Celery app for ``settings`` and return it.

    Nothing configures the app on import: a worker's entry point (``services.<name>.worker``)
    calls this with :func:`pirqa.config.get_settings`, the API with its own settings, and a
    process that sends without either gets :func:`current_settings` on first use.
    """
    global _settings
    if _settings == settings:
        return app
    same_broker = _settings is not None and celery_config(_settings) == celery_config(settings)
    _settings = settings
    _resources.reset()
    if same_broker:  # another database or store, the same broker: keep its connections
        return app
    if settings.embedded_broker:
        for folder in broker_folders(settings).values():
            folder.mkdir(parents=True, exist_ok=True)
    app.conf.update(celery_config(settings))
    _forget_connections()
    return app


def _forget_connections() -> None:
    """Drop the broker connections, producers and result backend of an earlier configuration.

    Celery caches them on first use and has no public call to rebuild them for a new broker.
    """
    from kombu import pools

    # app.pool is kombu's process-wide pool for the broker URL: closing it without dropping
    # it from kombu's registry would hand the closed pool to the next use of that URL
    pools.reset()
    app._pool = None
    amqp = app.__dict__.get("amqp")
    if amqp is not None:
        amqp._producer_pool = None
    with contextlib.suppress(AttributeError):
        del app._local.backend


def current_settings() -> Settings:
    """The settings the app was configured with."""
    if _settings is None:
        configure(get_settings())
    assert _settings is not None
    return _settings


# ---------------------------------------------------------------------------------------------
# per-process resources (made after fork: a database connection must not cross a fork)


class _Resources:
    def __init__(self) -> None:
        self._pid: int | None = None
        self._engine: Any = None
        self._sessionmaker: Any = None
        self._store: Any = None
        self._lock = threading.Lock()

    def reset(self) -> None:
        with self._lock:
            if self._engine is not None and self._pid == os.getpid():
                with contextlib.suppress(Exception):
                    self._engine.dispose()
            self._pid = None
            self._engine = self._sessionmaker = self._store = None

    def _ensure(self) -> None:
        if self._pid == os.getpid() and self._engine is not None:
            return
        with self._lock:
            if self._pid == os.getpid() and self._engine is not None:
                return
            from pirqa.db import make_engine, make_sessionmaker

            settings = current_settings()
            if self._engine is not None:  # inherited over fork: drop without closing
                with contextlib.suppress(Exception):
                    self._engine.dispose(close=False)
            self._engine = make_engine(settings.database_url)
            self._sessionmaker = make_sessionmaker(self._engine)
            self._store = None
            self._pid = os.getpid()

    @contextlib.contextmanager
    def session(self) -> Iterator[Any]:
        self._ensure()
        session = self._sessionmaker()
        try:
            yield session
        finally:
            session.close()

    @property
    def store(self) -> Any:
        self._ensure()
        if self._store is None:
            self._store = open_store(current_settings())
        return self._store


_resources = _Resources()


def open_store(settings: Settings) -> Any:
    """Return the object store of ``settings`` (S3 when an endpoint is set, else a folder)."""
    from pirqa.storage import store_from_settings

    return store_from_settings(settings)


@contextlib.contextmanager
def db_session() -> Iterator[Any]:
    """A session on this process's engine (made lazily after fork)."""
    with _resources.session() as session:
        yield session


def _ping(queue: str) -> Callable[..., dict[str, Any]]:
    def ping(self: Task) -> dict[str, Any]:
        """Answer with the queue and worker that ran this task (proves routing)."""
        info = self.request.delivery_info or {}
        return {"queue": queue, "routing_key": info.get("routing_key"),
                "hostname": self.request.hostname, "pid": os.getpid(),
                "torch_loaded": "torch" in sys.modules}

    ping.__name__ = f"ping_{queue}"
    return ping


for _q in ALL_QUEUES:
    app.task(name=PING_TASKS[_q], bind=True, ignore_result=False, acks_late=False)(_ping(_q))
