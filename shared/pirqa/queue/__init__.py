"""The job queue of every Pirqa worker: Celery app, task base, sending, reconciler, workers.

=================================  ==========================================================
:mod:`pirqa.queue.app`             the Celery app, its configuration, per-process resources
:mod:`pirqa.queue.task`            the shared task base (:class:`PirqaTask`, :func:`job_task`)
:mod:`pirqa.queue.send`            sending a job's message (the API's only door)
:mod:`pirqa.queue.broker`          queue depths and waiting messages
:mod:`pirqa.queue.reconciler`      the beat entry that sends lost jobs again
:mod:`pirqa.queue.embedded`        ``celery worker`` command lines, the embedded workers
:mod:`pirqa.queue.hooks`           worker process hooks: ``/metrics``, per-child state
=================================  ==========================================================

Importing the package configures nothing: a worker's entry point calls :func:`configure`.
The names below are re-exported for callers that use several parts.
"""

from pirqa.queue import hooks  # noqa: F401 - the worker process hooks, on the app
from pirqa.queue.app import (
    ALL_QUEUES,
    GPU_QUEUES,
    JOB_TASKS,
    MAINTENANCE_QUEUE,
    PING_TASKS,
    QUEUES,
    RECONCILE_TASK,
    TRAIN_SCHEDULE_TASK,
    app,
    broker_folders,
    celery_app,
    celery_config,
    configure,
    current_settings,
    db_session,
    open_store,
    settings_env,
)
from pirqa.queue.broker import queue_depths, waiting_task_ids
from pirqa.queue.embedded import (
    EmbeddedWorkers,
    start_embedded_workers,
    stop_processes,
    worker_argv,
)
from pirqa.queue.reconciler import ReconcileReport, prune_processed, reconcile, reconcile_jobs
from pirqa.queue.send import enqueue_job, new_task_id, send_job
from pirqa.queue.task import (
    INTERNAL_ERROR,
    TIME_LIMIT_ERROR,
    TRANSIENT_ERROR,
    JobAborted,
    JobContext,
    JobInfo,
    PirqaTask,
    backoff_s,
    is_transient,
    job_task,
)

__all__ = [
    "ALL_QUEUES", "GPU_QUEUES", "INTERNAL_ERROR", "JOB_TASKS", "MAINTENANCE_QUEUE", "PING_TASKS",
    "QUEUES", "RECONCILE_TASK", "TIME_LIMIT_ERROR", "TRAIN_SCHEDULE_TASK", "TRANSIENT_ERROR",
    "EmbeddedWorkers", "JobAborted", "JobContext", "JobInfo", "PirqaTask", "ReconcileReport",
    "app", "backoff_s", "broker_folders", "celery_app", "celery_config", "configure",
    "current_settings", "db_session", "enqueue_job", "is_transient", "job_task", "new_task_id",
    "open_store", "prune_processed", "queue_depths", "reconcile", "reconcile_jobs", "send_job",
    "settings_env", "start_embedded_workers", "stop_processes", "waiting_task_ids",
    "worker_argv",
]
