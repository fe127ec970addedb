"""A test-only task that kills the worker process running it (``os._exit``), every time.

It exists only for the outage tests: it is not in any task module of the services, and only a
worker started with ``celery worker --include crash_tasks`` (with tests/integration on
PYTHONPATH) registers it. Its job rows are ordinary ``project`` jobs whose message names this
task instead of the projector's, so everything around the task (start_attempt, attempt
counting, redelivery on a lost worker, the final error) is the production code.
"""

from __future__ import annotations

import os

from pirqa.queue import JobContext, job_task

CRASH_TASK = "pirqa.projection.crash_always"


@job_task(CRASH_TASK)
def crash_always(ctx: JobContext) -> None:
    """Die as a segfaulting native library would: no exception, no cleanup, exit code 70."""
    os._exit(70)
