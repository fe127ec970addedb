from __future__ import annotations

import logging

from sqlalchemy import select
from sqlalchemy.orm import Session

from pirqa import jobs
from pirqa.db import Job
from pirqa.errors import PirqaInputError
from services.api.errors import Conflict, Invalid, not_found
from services.api.jobs.schemas import JobCreate
from services.api.models import service as models
from services.api.quotas import check_jobs
from services.api.structures import service as structures
from services.api.uploads import service as uploads

log = logging.getLogger("pirqa.api.jobs")


def _queue():
    """The worker side's queue module, or None where it is not installed."""
    try:
        from pirqa import queue
    except ImportError:
        return None
    return queue


def get(session: Session, *, team_id: str, job_id: str) -> Job | None:
    return jobs.get_job(session, job_id, team_id=team_id)


def list_jobs(session: Session, *, team_id: str, state: str | None, kind: str | None,
              limit: int, offset: int) -> list[Job]:
    stmt = select(Job).where(Job.team_id == team_id)
    if state:
        stmt = stmt.where(Job.state == state)
    if kind:
        stmt = stmt.where(Job.kind == kind)
    return list(session.scalars(stmt.order_by(Job.created_at.desc(), Job.id)
                                .limit(limit).offset(offset)))


def _check_inputs(session: Session, *, team_id: str, body: JobCreate) -> None:
    if body.kind == "project" and (body.structure_id is None or body.upload_id is None):
        raise Invalid("a project job needs structure_id (what to cut out) and upload_id (the "
                      "committed cloud)")
    if body.structure_id is not None and structures.get(
            session, team_id=team_id, structure_id=body.structure_id) is None:
        raise not_found("structure", body.structure_id)
    if body.upload_id is not None:
        upload = uploads.get(session, team_id=team_id, upload_id=body.upload_id)
        if upload is None:
            raise not_found("upload", body.upload_id)
        if upload.state != "committed":
            raise Conflict(f"upload {upload.id} is {upload.state}, not committed; send its "
                           "parts and commit it before submitting a job")
    if body.model_version_id is not None and models.get(
            session, team_id=team_id, model_id=body.model_version_id) is None:
        raise not_found("model version", body.model_version_id)
    queue = _queue()
    tasks = getattr(queue, "JOB_TASKS", None)
    if tasks is not None and body.kind not in tasks:
        raise Invalid(f"jobs of kind {body.kind!r} cannot run on this installation yet; "
                      f"available: {', '.join(sorted(tasks))}")


def _same_request(job: Job, body: JobCreate) -> bool:
    return (job.kind, job.structure_id, job.upload_id, job.model_version_id,
            job.params or {}) == (body.kind, body.structure_id, body.upload_id,
                                  body.model_version_id, body.params or {})


def submit(session: Session, *, team_id: str, body: JobCreate, idempotency_key: str | None,
           max_attempts: int, retry_after_s: int = 30) -> tuple[Job, bool]:
    """Create and enqueue a job; return (job, created). A repeated key returns its job."""
    if idempotency_key is not None:
        idempotency_key = idempotency_key.strip()
        if not 1 <= len(idempotency_key) <= 255 or not idempotency_key.isprintable():
            raise Invalid("the Idempotency-Key header must be 1 to 255 printable characters")
        existing = jobs.find_by_idempotency_key(session, team_id=team_id,
                                                idempotency_key=idempotency_key)
        if existing is not None:
            if not _same_request(existing, body):
                raise Conflict(f"the Idempotency-Key {idempotency_key!r} was used for a "
                               f"different job ({existing.id}); use a new key for a new job")
            return existing, False
    _check_inputs(session, team_id=team_id, body=body)
    check_jobs(session, team_id=team_id, retry_after_s=retry_after_s)  # locks the team row
    job = jobs.create_job(session, team_id=team_id, kind=body.kind,
                          structure_id=body.structure_id, upload_id=body.upload_id,
                          params=body.params, idempotency_key=idempotency_key,
                          max_attempts=max_attempts, model_version_id=body.model_version_id)
    if job.state == "queued" and job.enqueued_at is None:
        enqueue(session, job=job)
    return jobs.get_job(session, job.id) or job, True


def enqueue(session: Session, *, job: Job) -> None:
    """Send the queued job to its worker queue; without a queue module it stays queued and
    the reconciler sends it once one runs."""
    queue = _queue()
    if queue is None:
        log.warning("pirqa.queue is not installed: job %s stays queued", job.id)
        return
    try:
        task_id = queue.enqueue_job(job.id, job.kind)
    except PirqaInputError as exc:
        jobs.fail(session, job.id, error=exc.message)
        return
    jobs.mark_enqueued(session, job.id, task_id=task_id)


def cancel(session: Session, *, job: Job) -> Job:
    return jobs.cancel(session, job.id)


def retry(session: Session, *, job: Job) -> Job:
    queued = jobs.retry(session, job.id)
    enqueue(session, job=queued)
    return jobs.get_job(session, job.id) or queued
