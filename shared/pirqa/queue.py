"""The one Celery app of every Pirqa service, its shared task base and the reconciler.

PostgreSQL is the source of truth for job state (:mod:`pirqa.jobs`); the broker only carries
job ids. That makes a lost message cheap: the reconciler (a Celery beat entry) finds jobs whose
message never started, or whose worker stopped sending heartbeats, and sends them again, and a
duplicate delivery does nothing because :func:`pirqa.jobs.start_attempt` lets only one run.

Queues: ``projection`` (services.projector), ``inference`` (services.inferencer, one task per
GPU), ``training`` (services.trainer) and ``maintenance`` (the reconciler, consumed by the
process that also runs beat, so that no long job can hold it up). Tasks are routed by name:
``pirqa.<queue>.<task>``.

Tasks are thin (STYLE.md rule 4)::

    @job_task("pirqa.projection.project")
    def project(ctx: JobContext) -> None:
        with ctx.stage("download", until=0.2):
            path = ctx.download(ctx.job.upload_key)
        ...

:class:`PirqaTask` does the rest once: sessions, ``start_attempt``, heartbeats, stage and
progress, metrics, automatic retries with exponential back-off for transient storage and
database faults only, and the final ``fail`` with a sentence the user can act on.

With an empty ``broker_url`` the *embedded* broker is used: kombu's ``filesystem://`` transport
with folders under ``data_dir/broker``, which needs no server; :func:`start_embedded_workers`
starts worker and beat child processes for it (``pirqa serve``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

from celery import Celery, Task, bootsteps, signals
from celery.exceptions import Retry, SoftTimeLimitExceeded

from pirqa import metrics
from pirqa.config import Settings, get_settings
from pirqa.errors import PirqaInputError

log = logging.getLogger("pirqa.queue")

QUEUES = ("projection", "inference", "training")
MAINTENANCE_QUEUE = "maintenance"
ALL_QUEUES = (*QUEUES, MAINTENANCE_QUEUE)
# queues whose tasks hold a GPU: one task per GPU, so one worker process per GPU
GPU_QUEUES = ("inference", "training")

# the task that runs each job kind; a kind whose worker is not written yet is absent
JOB_TASKS: dict[str, str] = {
    "project": "pirqa.projection.project",
    "complete": "pirqa.inference.complete",
    "train": "pirqa.training.train",
}
RECONCILE_TASK = "pirqa.maintenance.reconcile"
# services.trainer: submits a fine-tuning job per team with enough new structures
TRAIN_SCHEDULE_TASK = "pirqa.maintenance.schedule_training"
PING_TASKS = {q: f"pirqa.{q}.ping" for q in ALL_QUEUES}

TASK_MODULES = ("services.projector.tasks", "services.inferencer.tasks",
                "services.inferencer.completion", "services.trainer.tasks", "pirqa.retention")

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
                # PIRQA_TRAIN_* variables are the trainer's own (services.trainer.training)
                "schedule": float(os.environ.get("PIRQA_TRAIN_SCHEDULE_INTERVAL_S") or 3600),
                "options": {"queue": MAINTENANCE_QUEUE, "expires": 600.0},
            },
            "retention": {  # stale uploads, orphaned multipart uploads and objects
                "task": "pirqa.maintenance.retention",
                "schedule": float(settings.retention_interval_s),
                "options": {"queue": MAINTENANCE_QUEUE, "expires": 600.0},
            },
        },
        "beat_schedule_filename": str(settings.data_dir / "beat-schedule"),
        "imports": TASK_MODULES,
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
    env: dict[str, str] = {}
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if isinstance(value, bool):
            text = "true" if value else "false"
        else:
            text = str(value)
        env[f"PIRQA_{f.name.upper()}"] = text
    return env


app = Celery("pirqa", set_as_current=True)
celery_app = app
_settings: Settings | None = None


def configure(settings: Settings) -> Celery:
    """(Re)configure the process's Celery app for ``settings`` and return it.

    Called on import with :func:`pirqa.config.get_settings`; a process that builds its own
    settings (tests, ``create_app(settings)``) calls it again before enqueuing.
    """
    global _settings
    if _settings == settings:
        return app
    _settings = settings
    conf = celery_config(settings)
    if settings.embedded_broker:
        for folder in broker_folders(settings).values():
            folder.mkdir(parents=True, exist_ok=True)
    app.conf.update(conf)
    _forget_connections()
    _resources.reset()
    return app


def _forget_connections() -> None:
    """Drop the broker connections, producers and result backend of an earlier configuration.

    Celery caches them on first use and has no public call to rebuild them for a new broker.
    """
    if app._pool is not None:
        with contextlib.suppress(Exception):
            app._pool.force_close_all()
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
# transient faults and back-off


def _transient_types() -> tuple[type[BaseException], ...]:
    import urllib3.exceptions
    from sqlalchemy import exc as sa_exc

    return (urllib3.exceptions.HTTPError, sa_exc.OperationalError, sa_exc.DisconnectionError,
            sa_exc.TimeoutError, ConnectionError, TimeoutError)


def is_transient(exc: BaseException) -> bool:
    """True for faults worth retrying: storage or database unreachable, S3 5xx, timeouts.

    Never for :class:`PirqaInputError` (bad input stays bad) nor for bugs.
    """
    if isinstance(exc, PirqaInputError):
        return False
    from minio.error import S3Error, ServerError
    from sqlalchemy import exc as sa_exc

    if isinstance(exc, ServerError):
        return exc.status_code >= 500
    if isinstance(exc, S3Error):
        status = getattr(exc.response, "status", 0) or 0
        return status >= 500 or exc.code in ("SlowDown", "ServiceUnavailable", "InternalError",
                                             "RequestTimeout")
    if isinstance(exc, sa_exc.DBAPIError) and exc.connection_invalidated:
        return True
    if isinstance(exc, _transient_types()):
        return True
    cause = exc.__cause__ or exc.__context__
    # a storage adapter may wrap the driver's error; look one level down
    return cause is not None and cause is not exc and isinstance(cause, _transient_types())


def backoff_s(retries: int, *, base: float = 1.0, maximum: float = 300.0,
              rng: random.Random | None = None) -> float:
    """Exponential back-off with full jitter: a delay in [base·2^n / 2, base·2^n], capped."""
    rng = rng or random
    ceiling = min(maximum, base * (2.0 ** max(0, retries)))
    return ceiling / 2 + rng.random() * ceiling / 2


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


# ---------------------------------------------------------------------------------------------
# the job context handed to thin tasks


class JobAborted(Exception):
    """The job stopped running under this attempt (cancelled, or taken over by another)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


@dataclasses.dataclass(frozen=True)
class JobInfo:
    """What a task needs to know about its job, read once at the start of an attempt."""

    id: str
    team_id: str
    kind: str
    attempts: int
    max_attempts: int
    params: dict[str, Any]
    structure_id: str | None
    upload_id: str | None
    model_version_id: str | None

    @property
    def prefix(self) -> str:
        """Object-key prefix of this job's outputs; re-runs overwrite the same keys."""
        return f"teams/{self.team_id}/jobs/{self.id}/"


class JobContext:
    """Stage/progress reporting, storage access and artifacts for one attempt of one job."""

    def __init__(self, job: JobInfo, *, settings: Settings, workdir: Path) -> None:
        self.job = job
        self.settings = settings
        self.workdir = workdir
        self.abort_reason: str | None = None
        self._stage: str | None = None
        self._stage_start = 0.0
        self._stage_end = 0.0
        self._progress = 0.0
        self.artifacts: list[str] = []

    # -- reporting -----------------------------------------------------------------------------

    def check(self) -> None:
        """Raise :class:`JobAborted` if the job was cancelled or taken over meanwhile."""
        if self.abort_reason is not None:
            raise JobAborted(self.abort_reason)

    def _report(self, progress: float) -> None:
        from pirqa.jobs import set_progress

        self.check()
        self._progress = max(self._progress, min(1.0, progress))
        with db_session() as session:
            if not set_progress(session, self.job.id, stage=self._stage,
                                progress=self._progress):
                self.abort_reason = _why_not_running(session, self.job.id)
        self.check()

    @contextlib.contextmanager
    def stage(self, name: str, *, until: float) -> Iterator[JobContext]:
        """Run one named stage whose progress ends at ``until`` (0..1)."""
        start = self._progress
        self._stage, self._stage_start, self._stage_end = name, start, max(start, until)
        self._report(start)
        t0 = time.monotonic()
        yield self
        metrics.STAGE_DURATION.labels(self.job.kind, name).observe(time.monotonic() - t0)
        self._report(self._stage_end)

    def progress(self, fraction: float) -> None:
        """Report progress ``fraction`` (0..1) through the current stage."""
        f = min(1.0, max(0.0, float(fraction)))
        self._report(self._stage_start + f * (self._stage_end - self._stage_start))

    def count_points(self, n: int) -> None:
        metrics.POINTS_PROCESSED.labels(self.job.kind).inc(int(n))

    # -- storage ---------------------------------------------------------------------------------

    @property
    def store(self) -> Any:
        return _resources.store

    def download(self, key: str, name: str | None = None) -> Path:
        """Fetch object ``key`` into the attempt's work folder and return the local path."""
        target = self.workdir / (name or Path(key).name or "object")
        self.store.get_file(key, target)
        metrics.BYTES_MOVED.labels("download").inc(target.stat().st_size)
        return target

    def store_artifact(self, name: str, path: Path, content_type: str) -> str:
        """Upload ``path`` as the job's artifact ``name`` (overwriting a previous run's)."""
        from pirqa.jobs import put_artifact
        from pirqa.storage import artifact_key, sha256_file

        key = artifact_key(self.job.team_id, self.job.id, name)
        size = path.stat().st_size
        digest = sha256_file(path)
        self.store.put_file(key, path, content_type=content_type)
        metrics.BYTES_MOVED.labels("upload").inc(size)
        with db_session() as session:
            put_artifact(session, job_id=self.job.id, name=name, key=key,
                         content_type=content_type, size_bytes=size, sha256=digest)
        self.artifacts.append(name)
        return key


def _why_not_running(session: Any, job_id: str) -> str:
    from pirqa.jobs import get_job

    job = get_job(session, job_id)
    if job is None:
        return "deleted"
    return job.state if job.state != "running" else "superseded"


class _Heartbeat(threading.Thread):
    """Beat every ``interval`` seconds; note when the job is no longer this attempt's."""

    def __init__(self, ctx: JobContext, task_id: str, interval: float) -> None:
        super().__init__(name=f"heartbeat-{ctx.job.id[:8]}", daemon=True)
        self.ctx, self.task_id, self.interval = ctx, task_id, interval
        self._stop_event = threading.Event()

    def run(self) -> None:
        from pirqa.jobs import get_job, heartbeat

        while not self._stop_event.wait(self.interval):
            try:
                with db_session() as session:
                    if not heartbeat(session, self.ctx.job.id):
                        self.ctx.abort_reason = _why_not_running(session, self.ctx.job.id)
                        return
                    job = get_job(session, self.ctx.job.id)
                    if job is not None and job.task_id not in (None, self.task_id):
                        self.ctx.abort_reason = "superseded"
                        return
            except Exception as exc:  # noqa: BLE001 - a missed beat is retried next period
                log.warning("heartbeat of job %s failed: %s", self.ctx.job.id, exc)

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=5)


# ---------------------------------------------------------------------------------------------
# the shared task base


INTERNAL_ERROR = ("The job stopped on an internal error ({name}) that is not caused by its "
                  "input; retry it, and if it fails again ask the operators to look for job "
                  "{job_id} in the worker log.")
TRANSIENT_ERROR = ("The object store or the database could not be reached on each of the job's "
                   "{attempts} attempts (last: {what}); retry the job once the service is back.")
TIME_LIMIT_ERROR = ("The job ran longer than its time limit of {limit} s and was stopped; "
                    "crop the structure to a smaller footprint or ask the operators to raise "
                    "PIRQA_TASK_SOFT_TIME_LIMIT_S.")


class PirqaTask(Task):
    """Base of every job task: one attempt of one job, with its bookkeeping done once."""

    acks_late = True
    reject_on_worker_lost = True
    ignore_result = True
    # back-off bounds (seconds) for transient faults; attempts are bounded by the job's own
    # max_attempts, this is the broker-level safety net when even the database is down
    retry_backoff_base = 1.0
    retry_backoff_max = 300.0
    max_retries = 20
    job_body: Callable[[JobContext], Any] | None = None

    def run_job(self, job_id: str) -> dict[str, Any]:
        from pirqa.jobs import succeed

        settings = current_settings()
        task_id = self.request.id
        try:
            started = self._start(job_id, task_id=task_id, settings=settings)
        except Exception as exc:
            if not is_transient(exc):
                raise
            # the database is unreachable before anything happened: try the message again
            metrics.TASK_RETRIES.labels(_kind_of_task(self.name), type(exc).__name__).inc()
            raise self.retry(exc=exc, countdown=backoff_s(
                self.request.retries, base=self.retry_backoff_base,
                maximum=self.retry_backoff_max), max_retries=self.max_retries) from exc
        if not isinstance(started, JobInfo):
            return started
        info = started

        # big inputs: under data_dir (a volume), not /tmp (often a small tmpfs)
        work_root = settings.data_dir / "work"
        work_root.mkdir(parents=True, exist_ok=True)
        workdir = Path(tempfile.mkdtemp(prefix=f"job-{job_id[:8]}-", dir=work_root))
        ctx = JobContext(info, settings=settings, workdir=workdir)
        beat = _Heartbeat(ctx, task_id, float(settings.heartbeat_interval_s))
        beat.start()
        metrics.job_started(info.kind)
        t0 = time.monotonic()
        status = "failed"
        try:
            assert self.job_body is not None
            self.job_body(ctx)
            ctx.check()
            with db_session() as session:
                status = "succeeded" if succeed(session, job_id) else _why_not_running(
                    session, job_id)
            return {"job_id": job_id, "outcome": status, "artifacts": ctx.artifacts}
        except JobAborted as exc:
            status = "cancelled" if exc.reason == "cancelled" else "superseded"
            log.info("job %s stopped: %s", job_id, exc.reason)
            return {"job_id": job_id, "outcome": exc.reason}
        except PirqaInputError as exc:
            self._fail(job_id, _user_message(exc, workdir))
            return {"job_id": job_id, "outcome": "failed"}
        except SoftTimeLimitExceeded:
            self._fail(job_id, TIME_LIMIT_ERROR.format(limit=settings.task_soft_time_limit_s))
            return {"job_id": job_id, "outcome": "failed"}
        except Retry:
            status = "retried"
            raise
        except Exception as exc:
            if is_transient(exc):
                status = "retried"
                status = self._retry_transient(info, exc)  # raises Retry unless it failed
                return {"job_id": job_id, "outcome": status}
            log.exception("job %s failed on an internal error", job_id)
            self._fail(job_id, INTERNAL_ERROR.format(name=type(exc).__name__, job_id=job_id))
            raise
        finally:
            beat.stop()
            shutil.rmtree(workdir, ignore_errors=True)
            metrics.job_ended(info.kind, status if status != "superseded" else "retried",
                              time.monotonic() - t0)

    def _start(self, job_id: str, *, task_id: str, settings: Settings) -> JobInfo | dict:
        """Start the attempt; return the job's info, or the outcome when it must not run."""
        from pirqa.jobs import get_job, start_attempt

        with db_session() as session:
            job = get_job(session, job_id)
            if job is None:
                log.warning("job %s does not exist; message %s dropped", job_id, task_id)
                return {"job_id": job_id, "outcome": "missing"}
            # the same message delivered again means its earlier run died (worker lost, or
            # the broker's visibility timeout): take the job over at once
            redelivered = job.state == "running" and job.task_id == task_id
            stale = 0.0 if redelivered else float(settings.job_lost_after_s)
            before = job.state
            if not start_attempt(session, job_id, task_id=task_id, stale_after_s=stale):
                job = get_job(session, job_id)
                if job is not None and job.state == "failed" and before != "failed":
                    metrics.JOBS_FINISHED.labels(job.kind, "failed").inc()
                log.info("job %s not started by %s (state %s)", job_id, task_id,
                         job.state if job else "gone")
                return {"job_id": job_id, "outcome": "skipped"}
            job = get_job(session, job_id)
            return JobInfo(id=job.id, team_id=job.team_id, kind=job.kind,
                           attempts=job.attempts, max_attempts=job.max_attempts,
                           params=dict(job.params or {}), structure_id=job.structure_id,
                           upload_id=job.upload_id, model_version_id=job.model_version_id)

    def _fail(self, job_id: str, error: str) -> None:
        from pirqa.jobs import fail

        with db_session() as session:
            fail(session, job_id, error=error)

    def _retry_transient(self, info: JobInfo, exc: BaseException) -> str:
        """Put the job back and retry after a back-off; fail it when attempts are used up."""
        from pirqa.jobs import mark_enqueued, requeue

        what = f"{type(exc).__name__}: {str(exc)[:160]}"
        metrics.TASK_RETRIES.labels(info.kind, type(exc).__name__).inc()
        if info.attempts >= info.max_attempts or self.request.retries >= self.max_retries:
            self._fail(info.id, TRANSIENT_ERROR.format(attempts=info.attempts, what=what))
            return "failed"
        delay = backoff_s(self.request.retries, base=self.retry_backoff_base,
                          maximum=self.retry_backoff_max)
        log.warning("job %s: transient fault (%s); retry in %.1f s", info.id, what, delay)
        try:
            with db_session() as session:
                if requeue(session, info.id) == "queued":
                    # not "lost" before the retry is due: the reconciler waits for it
                    from pirqa.db import utcnow

                    mark_enqueued(session, info.id, task_id=self.request.id,
                                  now=utcnow() + timedelta(seconds=delay))
        except Exception as db_exc:  # noqa: BLE001 - the database may be what is down
            log.warning("job %s: could not record the retry (%s)", info.id, db_exc)
        raise self.retry(exc=exc, countdown=delay, max_retries=self.max_retries)


def _kind_of_task(name: str) -> str:
    return next((kind for kind, task in JOB_TASKS.items() if task == name), "unknown")


def _user_message(exc: PirqaInputError, workdir: Path) -> str:
    """The input error as a sentence; a source inside the work folder is not the user's."""
    source = exc.source
    if source and str(source).startswith(str(workdir)):
        source = None
    text = exc.message.strip()
    if not text.endswith("."):
        text += "."
    return f"{source}: {text}" if source else text[0].upper() + text[1:]


def job_task(name: str, **options: Any) -> Callable[[Callable[[JobContext], Any]], Task]:
    """Register ``body(ctx)`` as the job task ``name`` (routed to the queue it names)."""

    def decorate(body: Callable[[JobContext], Any]) -> Task:
        def run(self: PirqaTask, job_id: str) -> dict[str, Any]:
            return self.run_job(job_id)

        run.__name__ = body.__name__
        run.__doc__ = body.__doc__
        task = app.task(name=name, base=PirqaTask, bind=True, job_body=staticmethod(body),
                        **options)(run)
        return task

    return decorate


# ---------------------------------------------------------------------------------------------
# sending


def _publish(job_id: str, kind: str, *, task_id: str) -> bool:
    """Send the job's message; False (logged) when the broker cannot be reached."""
    name = JOB_TASKS.get(kind)
    if name is None:
        raise PirqaInputError(
            f"jobs of kind {kind!r} cannot run on this installation yet (no worker has that "
            f"task); use one of {', '.join(sorted(JOB_TASKS))}", source="kind")
    current_settings()
    try:
        # job results live in the database: never touch the result backend when sending
        app.send_task(name, args=[job_id], task_id=task_id, ignore_result=True, retry=True,
                      retry_policy={"max_retries": 1, "interval_start": 0.1,
                                    "interval_step": 0.2, "interval_max": 0.5})
    except Exception as exc:  # noqa: BLE001 - any broker fault: the reconciler sends it again
        log.warning("could not send job %s to the broker (%s); the reconciler will retry",
                    job_id, exc)
        return False
    return True


def new_task_id() -> str:
    import uuid

    return str(uuid.uuid4())


def enqueue_job(job_id: str, kind: str) -> str:
    """Send the queued job to its worker queue and return the message's task id.

    Never fails on a broker fault: the job is in the database, so the reconciler sends it
    again within ``job_lost_after_s``. Raises :class:`PirqaInputError` for a job kind that has
    no task. The caller records the id with :func:`pirqa.jobs.mark_enqueued`.
    """
    task_id = new_task_id()
    send_job(job_id, kind, task_id=task_id)
    return task_id


def send_job(job_id: str, kind: str, *, task_id: str) -> bool:
    """Send the message of a job already recorded as sent with ``task_id``; like
    :func:`enqueue_job`, never fails on a broker fault (False, logged)."""
    sent = _publish(job_id, kind, task_id=task_id)
    metrics.JOBS_SUBMITTED.labels(kind).inc()
    return sent


# ---------------------------------------------------------------------------------------------
# the broker, inspected (queue depth, messages waiting)


def _redis_client(url: str) -> Any:
    import redis

    return redis.Redis.from_url(url, socket_timeout=2, socket_connect_timeout=2)


def _redis_keys(queue: str) -> list[str]:
    return [queue] + [f"{queue}{_REDIS_PRIORITY_SEP}{p}" for p in _REDIS_PRIORITY_STEPS[1:]]


def _fs_messages(settings: Settings, queue: str) -> list[Path]:
    folder = broker_folders(settings)["queue"]
    suffix = f".{queue}.msg"
    try:
        return [folder / n for n in os.listdir(folder) if n.partition(".")[2] == suffix[1:]]
    except FileNotFoundError:
        return []


def queue_depths(settings: Settings | None = None) -> dict[str, int]:
    """Return ``{queue: messages waiting}`` (Redis list lengths, or embedded message files)."""
    settings = settings or current_settings()
    if settings.embedded_broker:
        return {q: len(_fs_messages(settings, q)) for q in ALL_QUEUES}
    client = _redis_client(settings.broker_url)
    try:
        pipe = client.pipeline()
        for q in ALL_QUEUES:
            for key in _redis_keys(q):
                pipe.llen(key)
        counts = pipe.execute()
    finally:
        client.close()
    per = len(_REDIS_PRIORITY_STEPS)
    return {q: int(sum(counts[i * per:(i + 1) * per])) for i, q in enumerate(ALL_QUEUES)}


def _message_task_id(raw: bytes | str) -> str | None:
    try:
        message = json.loads(raw)
    except (ValueError, TypeError):
        return None
    headers = message.get("headers") or {}
    return headers.get("id") or (message.get("properties") or {}).get("correlation_id")


def waiting_task_ids(settings: Settings | None = None) -> set[str]:
    """Return the task ids of every message waiting in a job queue (not yet delivered)."""
    settings = settings or current_settings()
    ids: set[str] = set()
    if settings.embedded_broker:
        for q in QUEUES:
            for path in _fs_messages(settings, q):
                with contextlib.suppress(OSError):
                    tid = _message_task_id(path.read_bytes())
                    if tid:
                        ids.add(tid)
        return ids
    client = _redis_client(settings.broker_url)
    try:
        for q in QUEUES:
            for key in _redis_keys(q):
                for raw in client.lrange(key, 0, -1):
                    tid = _message_task_id(raw)
                    if tid:
                        ids.add(tid)
    finally:
        client.close()
    return ids


# ---------------------------------------------------------------------------------------------
# the reconciler


@dataclasses.dataclass
class ReconcileReport:
    requeued: list[str] = dataclasses.field(default_factory=list)
    failed: list[str] = dataclasses.field(default_factory=list)
    waiting: list[str] = dataclasses.field(default_factory=list)

    def as_dict(self) -> dict[str, list[str]]:
        return dataclasses.asdict(self)


def reconcile_jobs(session: Any, settings: Settings, *,
                   send: Callable[[str, str, str], bool] | None = None,
                   waiting: set[str] | None = None) -> ReconcileReport:
    """Re-send jobs whose message was lost and fail those past their attempt limit.

    * a running job without a heartbeat for ``job_lost_after_s`` lost its worker: it goes back
      to the queue (or fails, with the reason, when it has used its attempts) and is sent again;
    * a queued job enqueued longer than ``job_lost_after_s`` ago whose message is not waiting in
      the broker (Redis restarted, the publish failed) is sent again. One still waiting behind
      others is left alone, so a long queue is not reshuffled.
    """
    from pirqa.jobs import fail, list_stale, mark_enqueued, requeue

    send = send or (lambda job_id, kind, task_id: _publish(job_id, kind, task_id=task_id))
    report = ReconcileReport()
    stale = list_stale(session, lost_after_s=float(settings.job_lost_after_s))
    if not stale:
        return report
    if waiting is None:
        try:
            waiting = waiting_task_ids(settings)
        except Exception as exc:  # noqa: BLE001 - broker down: nothing can be sent anyway
            log.warning("reconciler: broker unreachable (%s); trying again next period", exc)
            return report
    for job in stale:
        job_id, kind, state, task_id = job.id, job.kind, job.state, job.task_id
        if state == "running":
            state = requeue(session, job_id)
            if state == "failed":
                report.failed.append(job_id)
                metrics.RECONCILER_ACTIONS.labels("failed").inc()
                metrics.JOBS_FINISHED.labels(kind, "failed").inc()
                continue
            if state != "queued":
                continue
        elif task_id is not None and task_id in waiting:
            report.waiting.append(job_id)
            continue
        new_id = new_task_id()
        try:
            sent = send(job_id, kind, new_id)
        except PirqaInputError as exc:
            fail(session, job_id, error=exc.message[0].upper() + exc.message[1:] + ".")
            report.failed.append(job_id)
            metrics.RECONCILER_ACTIONS.labels("failed").inc()
            metrics.JOBS_FINISHED.labels(kind, "failed").inc()
            continue
        if sent:
            mark_enqueued(session, job_id, task_id=new_id)
            report.requeued.append(job_id)
            metrics.RECONCILER_ACTIONS.labels("requeued").inc()
    return report


def prune_processed(settings: Settings, *, older_than_s: float = 3600.0) -> int:
    """Delete the embedded broker's processed message files older than ``older_than_s``."""
    folder = broker_folders(settings)["processed"]
    cutoff = time.time() - older_than_s
    n = 0
    with contextlib.suppress(FileNotFoundError):
        for entry in os.scandir(folder):
            with contextlib.suppress(OSError):
                if entry.stat().st_mtime < cutoff:
                    os.unlink(entry.path)
                    n += 1
    return n


@app.task(name=RECONCILE_TASK, ignore_result=True, acks_late=False)
def reconcile() -> dict[str, list[str]]:
    """The beat entry: reconcile jobs with the broker (see :func:`reconcile_jobs`)."""
    settings = current_settings()
    with db_session() as session:
        report = reconcile_jobs(session, settings)
    if settings.embedded_broker:
        prune_processed(settings)
    if report.requeued or report.failed:
        log.info("reconciler: requeued %s, failed %s", report.requeued, report.failed)
    return report.as_dict()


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


# ---------------------------------------------------------------------------------------------
# worker process hooks: a /metrics server in the main process, clean state in each child


class MetricsServer(bootsteps.StartStopStep):
    """Serve ``/metrics`` from the worker's main process (``--metrics-port``, 0: off)."""

    def __init__(self, parent: Any, metrics_port: int | None = None, **options: Any) -> None:
        super().__init__(parent, **options)
        self.port = int(metrics_port or 0)
        self.server: Any = None

    def start(self, parent: Any) -> None:
        if self.port:
            self.server = metrics.start_metrics_server(
                self.port, queue_depth=lambda: queue_depths(current_settings()))
            log.info("metrics on port %d", self.port)

    def stop(self, parent: Any) -> None:
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.shutdown()
            self.server = None


def _add_worker_options() -> None:
    import click

    app.user_options["worker"].add(click.Option(
        ("--metrics-port",), type=int, default=0, show_default=True,
        help="Serve Prometheus /metrics on this port from the worker's main process (0: off)."))
    app.steps["worker"].add(MetricsServer)


_add_worker_options()


@signals.worker_process_init.connect
def _child_started(**_: Any) -> None:
    # a prefork child must open its own connections (and CUDA, lazily, in the task)
    _resources.reset()


@signals.worker_process_shutdown.connect
def _child_stopped(pid: int | None = None, **_: Any) -> None:
    metrics.mark_process_dead(pid or os.getpid())


# ---------------------------------------------------------------------------------------------
# the embedded default: worker and beat child processes on this machine


def worker_argv(queues: list[str] | tuple[str, ...], *, concurrency: int = 1,
                hostname: str | None = None, loglevel: str = "INFO", beat: bool = False,
                metrics_port: int = 0, schedule: str | None = None,
                pool: str | None = None) -> list[str]:
    """The ``celery worker`` command line for ``queues`` (used by ``pirqa worker``)."""
    argv = [sys.executable, "-m", "celery", "-A", "pirqa.queue", "worker",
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


def start_embedded_workers(settings: Settings, *, loglevel: str = "INFO",
                           env: dict[str, str] | None = None) -> EmbeddedWorkers:
    """Start one worker per queue and one maintenance worker running beat; return a handle.

    The children get ``settings`` through ``PIRQA_*`` variables, so they see the same database,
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
            argv = worker_argv(queues, hostname=f"{name}@embedded", loglevel=loglevel,
                               beat=beat, schedule=str(settings.data_dir / "beat-schedule"))
            procs.append(subprocess.Popen(argv, env=child_env, stdout=log_file,
                                          stderr=subprocess.STDOUT, start_new_session=True))
    except Exception:
        stop_processes(procs, timeout=5)
        raise
    return EmbeddedWorkers(procs, logs)


configure(get_settings())
