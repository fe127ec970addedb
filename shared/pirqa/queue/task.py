"""The shared task base: one attempt of one job, its bookkeeping written once.

Tasks are thin (STYLE.md rule 4)::

    @job_task("pirqa.projection.project")
    def project(ctx: JobContext) -> None:
        with ctx.stage("download", until=0.2):
            path = ctx.download(ctx.job.upload_key)
        ...

:class:`PirqaTask` does the rest once: sessions, ``start_attempt``, heartbeats, stage and
progress, metrics, automatic retries with exponential back-off for transient storage and
database faults only, and the final ``fail`` with a sentence the user can act on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import random
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

from celery import Task
from celery.exceptions import Retry, SoftTimeLimitExceeded

from pirqa import faults, metrics
from pirqa.config import Settings
from pirqa.errors import PirqaInputError
from pirqa.queue.app import JOB_TASKS, _resources, app, current_settings, db_session

log = logging.getLogger("pirqa.queue")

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
    ceiling = min(maximum, base * (2.0 ** max(0, retries)))
    draw = rng.random() if rng is not None else random.random()
    return ceiling / 2 + draw * ceiling / 2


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
        from pirqa.jobs import check_artifact_quota, put_artifact
        from pirqa.storage import artifact_key, sha256_file

        key = artifact_key(self.job.team_id, self.job.id, name)
        size = path.stat().st_size
        with db_session() as session:  # the storage quota counts artifacts: check first
            check_artifact_quota(session, job_id=self.job.id, name=name, size_bytes=size)
        digest = sha256_file(path)
        self.store.put_file(key, path, content_type=content_type)
        faults.step(faults.JOB_ARTIFACT_STORED)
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
            faults.step(faults.JOB_BODY_DONE)
            with db_session() as session:
                status = "succeeded" if succeed(session, job_id) else _why_not_running(
                    session, job_id)
            faults.step(faults.JOB_SUCCEEDED)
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
            if job is None:  # deleted between its start and this read
                return {"job_id": job_id, "outcome": "missing"}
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

