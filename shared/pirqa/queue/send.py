"""Sending a job's message: the API's only door into the queue."""

from __future__ import annotations

import logging
import uuid

from pirqa import metrics
from pirqa.errors import PirqaInputError
from pirqa.queue.app import JOB_TASKS, PREVIEW_TASK, app, current_settings

log = logging.getLogger("pirqa.queue")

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



def send_preview(upload_id: str) -> bool:
    """Ask the projector for the top-down preview of committed upload ``upload_id``; False
    (logged) on a broker fault (the API sends it again when the preview is asked for)."""
    current_settings()
    try:
        app.send_task(PREVIEW_TASK, args=[upload_id], ignore_result=True, retry=True,
                      retry_policy={"max_retries": 1, "interval_start": 0.1,
                                    "interval_step": 0.2, "interval_max": 0.5})
    except Exception as exc:  # noqa: BLE001 - any broker fault: sent again on the next ask
        log.warning("could not send the preview of upload %s to the broker (%s)", upload_id,
                    exc)
        return False
    return True
