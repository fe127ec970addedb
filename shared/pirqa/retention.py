"""Retention: stale unfinished uploads are aborted, and objects no row refers to are deleted.

:func:`run_retention` (the beat task ``pirqa.maintenance.retention``, every
``retention_interval_s``) does four sweeps over the object store and the database:

1. **stale uploads**: an upload still ``created`` (never committed) ``upload_retention_s`` after
   it was created is aborted: its multipart upload and parts are dropped from the store, its
   part rows deleted, the row kept as ``aborted`` (so its id still answers, and its bytes no
   longer count against the team's quota);
2. **orphaned multipart uploads**: one in the store under ``teams/`` that no open upload row
   names and that is older than ``upload_retention_s`` (the API stopped between starting it and
   recording it) is aborted;
3. **orphaned objects**: an object under ``teams/<team>/jobs/<job>/`` whose job row is gone (a
   worker stored it after its structure or site was deleted), or under
   ``teams/<team>/uploads/<upload>/`` whose upload is gone or aborted, older than
   :data:`ORPHAN_GRACE_S`, is deleted;
4. **the local store's leftovers** (the embedded default): what a process killed while
   writing left in its ``tmp/`` folder (``LocalStore.sweep_tmp``).

Deleting a row first and its objects second (services/api) means the worst case is an object
without a row, which sweep 3 removes; never a row whose object is gone.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from pirqa.db import AuditEvent, Job, Upload, utcnow
from pirqa.queue.app import app, current_settings, db_session, open_store
from pirqa.storage import LocalStore, ObjectStore

log = logging.getLogger("pirqa.retention")

RETENTION_TASK = "pirqa.maintenance.retention"
# an object younger than this is never an orphan: its row may not be committed yet
ORPHAN_GRACE_S = 3600
_JOB_KEY = re.compile(r"^teams/([^/]+)/jobs/([^/]+)/")
_UPLOAD_KEY = re.compile(r"^teams/([^/]+)/uploads/([^/]+)/")


@dataclass
class RetentionReport:
    uploads_aborted: list[str] = field(default_factory=list)
    multipart_aborted: list[str] = field(default_factory=list)
    objects_deleted: list[str] = field(default_factory=list)
    tmp_removed: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, list[str]]:
        return {"uploads_aborted": self.uploads_aborted,
                "multipart_aborted": self.multipart_aborted,
                "objects_deleted": self.objects_deleted, "tmp_removed": self.tmp_removed}


def abort_stale_uploads(session: Session, store: ObjectStore, *, older_than_s: float,
                        now: datetime | None = None) -> list[str]:
    """Abort uploads never committed within ``older_than_s`` seconds; return their ids."""
    now = now or utcnow()
    cutoff = now - timedelta(seconds=older_than_s)
    stale = session.scalars(select(Upload).where(Upload.state == "created",
                                                 Upload.created_at < cutoff)).all()
    done = []
    for upload in stale:
        if upload.multipart_id:
            store.abort_multipart(upload.object_key, upload.multipart_id)
        store.delete(upload.object_key)
        upload.state, upload.aborted_at, upload.multipart_id = "aborted", now, None
        for part in list(upload.parts):
            session.delete(part)
        session.add(AuditEvent(team_id=upload.team_id, actor="retention",
                               action="upload.expire", target_type="upload",
                               target_id=upload.id, created_at=now,
                               details={"created_at": upload.created_at.isoformat(),
                                        "older_than_s": older_than_s}))
        session.commit()
        done.append(upload.id)
    return done


def abort_orphaned_multipart(session: Session, store: ObjectStore, *, older_than_s: float,
                             now: datetime | None = None) -> list[str]:
    """Abort store multipart uploads under ``teams/`` that no open upload row names."""
    now = now or utcnow()
    cutoff = now - timedelta(seconds=older_than_s)
    known = set(session.scalars(select(Upload.multipart_id).where(
        Upload.multipart_id.is_not(None))))
    done = []
    for mp in store.list_multipart("teams/"):
        if mp.upload_id in known or (mp.initiated is not None and mp.initiated >= cutoff):
            continue
        store.abort_multipart(mp.key, mp.upload_id)
        done.append(mp.key)
    return done


def delete_orphaned_objects(session: Session, store: ObjectStore, *,
                            grace_s: float = ORPHAN_GRACE_S,
                            now: datetime | None = None) -> list[str]:
    """Delete objects of jobs or uploads that no longer exist (older than ``grace_s``)."""
    now = now or utcnow()
    cutoff = now - timedelta(seconds=grace_s)
    job_ids: set[str] = set()
    upload_ids: set[str] = set()
    candidates = []
    for info in store.list("teams/"):
        if info.last_modified is not None and info.last_modified >= cutoff:
            continue
        if m := _JOB_KEY.match(info.key):
            job_ids.add(m.group(2))
            candidates.append((info.key, "job", m.group(2)))
        elif m := _UPLOAD_KEY.match(info.key):
            upload_ids.add(m.group(2))
            candidates.append((info.key, "upload", m.group(2)))
    live_jobs = _existing(session, Job.id, job_ids)
    live_uploads = _existing(session, Upload.id, upload_ids, Upload.state != "aborted")
    done = []
    for key, kind, ident in candidates:
        if ident in (live_jobs if kind == "job" else live_uploads):
            continue
        store.delete(key)
        done.append(key)
    return done


def _existing(session: Session, column: Any, ids: set[str], *where: Any) -> set[str]:
    found: set[str] = set()
    ordered = sorted(ids)
    for i in range(0, len(ordered), 500):
        found |= set(session.scalars(select(column).where(column.in_(ordered[i:i + 500]),
                                                          *where)))
    return found


def run_retention(session: Session, store: ObjectStore, *, upload_retention_s: float,
                  grace_s: float = ORPHAN_GRACE_S, now: datetime | None = None
                  ) -> RetentionReport:
    """The four sweeps of the module docstring, in order."""
    now = now or utcnow()
    report = RetentionReport()
    report.uploads_aborted = abort_stale_uploads(session, store, older_than_s=upload_retention_s,
                                                 now=now)
    report.multipart_aborted = abort_orphaned_multipart(
        session, store, older_than_s=upload_retention_s, now=now)
    report.objects_deleted = delete_orphaned_objects(session, store, grace_s=grace_s, now=now)
    if isinstance(store, LocalStore):
        report.tmp_removed = store.sweep_tmp(older_than_s=grace_s, now=now.timestamp())
    if report.uploads_aborted or report.multipart_aborted or report.objects_deleted:
        log.info("retention: aborted %d uploads and %d multipart uploads, deleted %d objects",
                 len(report.uploads_aborted), len(report.multipart_aborted),
                 len(report.objects_deleted))
    return report


@app.task(name=RETENTION_TASK, ignore_result=True, acks_late=False)
def retention_task() -> dict[str, list[str]]:
    """The beat entry (routed to the maintenance queue): :func:`run_retention` once."""
    settings = current_settings()
    with db_session() as session:
        return run_retention(session, open_store(settings),
                             upload_retention_s=float(settings.upload_retention_s)).as_dict()
