"""The reconciler: a beat entry that sends lost jobs again.

PostgreSQL is the source of truth for job state (:mod:`pirqa.jobs`); the broker only carries
job ids. That makes a lost message cheap: the reconciler finds jobs whose message never started,
or whose worker stopped sending heartbeats, and sends them again, and a duplicate delivery does
nothing because :func:`pirqa.jobs.start_attempt` lets only one run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Callable
from typing import Any

from pirqa import metrics
from pirqa.config import Settings
from pirqa.errors import PirqaInputError
from pirqa.queue.app import RECONCILE_TASK, app, broker_folders, current_settings, db_session
from pirqa.queue.broker import waiting_task_ids
from pirqa.queue.send import _publish, new_task_id

log = logging.getLogger("pirqa.queue")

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

