"""What a finished (or failing) job reports beside its artifacts: its ``result`` column."""

from __future__ import annotations

from typing import Any

from pirqa.queue.app import db_session


def record_result(job_id: str, values: dict[str, Any], *, version_id: str | None = None
                  ) -> None:
    """Add ``values`` to the job's ``result`` (and ``model_version_id`` when unset)."""
    from pirqa.db import Job

    with db_session() as session:
        job = session.get(Job, job_id)
        if job is None:
            return
        job.result = {**(job.result or {}), **values}
        if job.model_version_id is None and version_id is not None:
            job.model_version_id = version_id
        session.commit()
