from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from pirqa.db import Artifact, Job, utcnow
from pirqa.storage import ObjectStore


def artifacts_query(*, job: Job) -> Select:
    """A job's artifacts by name (unique within a job)."""
    return select(Artifact).where(Artifact.job_id == job.id).order_by(Artifact.name)


def get(session: Session, *, job: Job, name: str) -> Artifact | None:
    return session.scalars(select(Artifact).where(Artifact.job_id == job.id,
                                                  Artifact.name == name)).first()


def download_url(*, artifact: Artifact, store: ObjectStore, ttl_s: int) -> tuple[str, datetime]:
    """A presigned URL for one artifact and when it expires."""
    url = store.presign_get(artifact.object_key, ttl_s, filename=artifact.name)
    return url, utcnow() + timedelta(seconds=ttl_s)
