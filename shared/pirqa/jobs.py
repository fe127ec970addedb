"""The job state machine, shared by the API and the workers.

::

    queued ──start_attempt──▶ running ──succeed──▶ succeeded
      ▲  │                     │  │
      │  └──────cancel─────────┼──┴──fail──▶ failed
      │                        └──cancel──▶ cancelled
      └──retry (failed | cancelled) / requeue (lost running job)

PostgreSQL is the source of truth; the broker only carries job ids. Every function here is one
transition and **one transaction: it commits** the session it is given, so that a worker never
sees a job the API has not committed and a state change is never lost with a later error.
Transitions are conditional ``UPDATE ... WHERE state = ...`` statements, so two workers that
receive the same message cannot both start the job, and a late worker cannot overwrite a cancel.
All arguments after the session and job id are keyword-only; ``now`` defaults to the clock and
exists so that tests and the reconciler can pass their own.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from datetime import datetime, timedelta
from typing import Any, cast

from sqlalchemy import CursorResult, and_, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from pirqa.db.models import JOB_FINISHED, Artifact, Job, Site, Team, utcnow
from pirqa.errors import PirqaInputError
from pirqa.params import JOB_KINDS


class JobStateError(PirqaInputError):
    """A transition that the job's current state does not allow (the API answers 409)."""


class JobNotFoundError(PirqaInputError):
    """No job with that id (for that team)."""


def create_job(
    session: Session,
    *,
    team_id: str,
    kind: str,
    structure_id: str | None = None,
    upload_id: str | None = None,
    params: dict[str, Any] | None = None,
    idempotency_key: str | None = None,
    max_attempts: int = 3,
    model_version_id: str | None = None,
    check_existing: bool = True,
    before_commit: Callable[[Job], None] | None = None,
    task_id: str | None = None,
) -> Job:
    """Create a queued job, or return the team's existing job with the same idempotency key.

    ``check_existing=False`` skips the look-up for a caller that has just made it (a
    concurrent twin is still caught by the unique key). ``before_commit(job)`` runs after the
    row is flushed and before the commit, so that whatever it adds (an audit event) commits
    with the job or not at all. With ``task_id`` the job is written as already sent
    (``enqueued_at`` now): the caller sends that message after the commit.
    """
    if kind not in JOB_KINDS:
        raise PirqaInputError(f"unknown job kind {kind!r}; use one of {', '.join(JOB_KINDS)}",
                              source="kind")
    if idempotency_key is not None and check_existing:
        existing = find_by_idempotency_key(session, team_id=team_id,
                                           idempotency_key=idempotency_key)
        if existing is not None:
            return existing
    job = new_job(team_id=team_id, kind=kind, structure_id=structure_id, upload_id=upload_id,
                  params=params, idempotency_key=idempotency_key, max_attempts=max_attempts,
                  model_version_id=model_version_id, task_id=task_id)
    session.add(job)
    try:
        if before_commit is not None:
            session.flush()
            before_commit(job)
        session.commit()
    except IntegrityError:
        # a concurrent request with the same key won the race: return its job
        session.rollback()
        if idempotency_key is None:
            raise
        existing = find_by_idempotency_key(session, team_id=team_id,
                                           idempotency_key=idempotency_key)
        if existing is None:
            raise
        return existing
    return job


def new_job(*, team_id: str, kind: str, structure_id: str | None = None,
            upload_id: str | None = None, params: dict[str, Any] | None = None,
            idempotency_key: str | None = None, max_attempts: int = 3,
            model_version_id: str | None = None, task_id: str | None = None) -> Job:
    """A queued job's row, not yet added to a session (:func:`create_job` adds and commits
    one; a batch adds several and commits them together). With ``task_id`` it is written as
    already sent."""
    if kind not in JOB_KINDS:
        raise PirqaInputError(f"unknown job kind {kind!r}; use one of {', '.join(JOB_KINDS)}",
                              source="kind")
    job = Job(team_id=team_id, kind=kind, state="queued", structure_id=structure_id,
              upload_id=upload_id, params=dict(params or {}), idempotency_key=idempotency_key,
              max_attempts=max_attempts, model_version_id=model_version_id, progress=0.0,
              attempts=0, created_at=utcnow())
    if task_id is not None:
        job.task_id, job.enqueued_at = task_id, job.created_at
    return job


def find_by_idempotency_key(session: Session, *, team_id: str,
                            idempotency_key: str) -> Job | None:
    """Return the team's job submitted with ``idempotency_key``, if any."""
    return session.scalars(select(Job).where(Job.team_id == team_id,
                                             Job.idempotency_key == idempotency_key)).first()


def get_job(session: Session, job_id: str, *, team_id: str | None = None) -> Job | None:
    """Return the job (fresh from the database), or None; with ``team_id`` only that team's."""
    job = session.get(Job, job_id, populate_existing=True)
    if job is None or (team_id is not None and job.team_id != team_id):
        return None
    return job


def _require(session: Session, job_id: str) -> Job:
    job = get_job(session, job_id)
    if job is None:
        raise JobNotFoundError(f"job {job_id} does not exist", source="job_id")
    return job


def _transition(session: Session, job_id: str, where: Any, values: dict[str, Any]) -> bool:
    result = session.execute(
        update(Job).where(Job.id == job_id, where).values(**values)
        .execution_options(synchronize_session=False))
    session.commit()
    changed = cast(CursorResult, result).rowcount == 1  # an UPDATE's result has a rowcount
    if changed and values.get("state") in ("failed", "cancelled"):
        _end_training(session, job_id, values["state"])
    return changed


def _end_training(session: Session, job_id: str, state: str) -> None:
    """A training job that ended without its version fails that version and frees its key
    (see :mod:`pirqa.versions`); other kinds have no version to settle."""
    from pirqa import versions

    if session.scalar(select(Job.kind).where(Job.id == job_id)) == "train":
        versions.fail_training(session, job_id=job_id, reason=f"its training job was {state}")


def mark_enqueued(session: Session, job_id: str, *, task_id: str | None,
                  now: datetime | None = None) -> bool:
    """Record that a message for the queued job was sent to the broker."""
    return _transition(session, job_id, Job.state == "queued",
                       {"enqueued_at": now or utcnow(), "task_id": task_id})


def start_attempt(session: Session, job_id: str, *, task_id: str | None,
                  now: datetime | None = None, stale_after_s: float | None = None) -> bool:
    """Move a queued job to running and count the attempt; False means: do nothing.

    False when the job is cancelled, finished, or already running elsewhere (a duplicate
    delivery). With ``stale_after_s``, a running job whose heartbeat is older than that is taken
    over (its worker died and the broker redelivered the message). A job that has used up its
    attempts is failed here with a message saying so, and False is returned. A job whose team
    runs as many jobs as its ``quota_running_jobs`` stays queued (False), and the reconciler
    sends it again at its next period.
    """
    now = now or utcnow()
    startable = Job.state == "queued"
    if stale_after_s is not None:
        cutoff = now - timedelta(seconds=stale_after_s)
        startable = or_(startable, and_(Job.state == "running", or_(
            Job.heartbeat_at.is_(None), Job.heartbeat_at < cutoff)))
    exhausted = _transition(session, job_id, and_(startable, Job.attempts >= Job.max_attempts), {
        "state": "failed", "finished_at": now,
        "error": "The job was started the maximum number of times and never finished, "
                 "probably because its worker crashed or was stopped; check the input and "
                 "retry it.",
    })
    if exhausted:
        return False
    if _over_running_quota(session, job_id):
        # stays queued; with no enqueue time the reconciler sends it again next period
        _transition(session, job_id, Job.state == "queued", {"enqueued_at": None,
                                                             "task_id": None})
        return False
    return _transition(session, job_id, and_(startable, Job.attempts < Job.max_attempts), {
        "state": "running", "attempts": Job.attempts + 1, "started_at": now,
        "heartbeat_at": now, "task_id": task_id, "finished_at": None, "error": None,
    })


def _over_running_quota(session: Session, job_id: str) -> bool:
    """True if the job's team already runs as many jobs as its quota allows.

    The team's row stays locked (FOR UPDATE) until the caller's next commit, so that two
    workers starting jobs of one team at once cannot both take the last slot.
    """
    team_id, quota = session.execute(
        select(Team.id, Team.quota_running_jobs).join(Job, Job.team_id == Team.id)
        .where(Job.id == job_id)).first() or (None, None)
    if team_id is None or quota is None:
        return False
    session.execute(select(Team.id).where(Team.id == team_id).with_for_update())
    running = session.scalar(select(func.count()).select_from(Job).where(
        Job.team_id == team_id, Job.state == "running", Job.id != job_id)) or 0
    return running >= quota


def set_progress(session: Session, job_id: str, *, stage: str | None, progress: float,
                 now: datetime | None = None) -> bool:
    """Record the running job's stage and progress (0..1); False if it is no longer running.

    A worker that gets False should stop: the job was cancelled or taken over.
    """
    if not 0.0 <= progress <= 1.0:
        raise PirqaInputError(f"progress must be between 0 and 1, got {progress}",
                              source="progress")
    now = now or utcnow()
    return _transition(session, job_id, Job.state == "running",
                       {"stage": stage, "progress": float(progress), "heartbeat_at": now})


def heartbeat(session: Session, job_id: str, *, now: datetime | None = None) -> bool:
    """Tell the reconciler the running job is alive; False if it is no longer running."""
    return _transition(session, job_id, Job.state == "running", {"heartbeat_at": now or utcnow()})


def succeed(session: Session, job_id: str, *, now: datetime | None = None) -> bool:
    """Finish a running job successfully (progress 1); False if it was cancelled meanwhile.

    An ``index`` job's upload becomes the survey of the sites waiting for it
    (``sites.pending_survey_upload_id``) in the same transaction: a site's survey is always
    an indexed upload. (The job's row is locked by the UPDATE until the commit; the API
    locks it too before it marks a site as waiting, so neither misses the other.)"""
    now = now or utcnow()
    result = session.execute(
        update(Job).where(Job.id == job_id, Job.state == "running").values(
            state="succeeded", progress=1.0, stage="done", finished_at=now, heartbeat_at=now,
            error=None).returning(Job.kind, Job.upload_id)
        .execution_options(synchronize_session=False))
    row = result.first()
    if row is not None and row.kind == "index" and row.upload_id is not None:
        promote_survey(session, upload_id=row.upload_id)
    session.commit()
    return row is not None


def promote_survey(session: Session, *, upload_id: str) -> None:
    """Make ``upload_id`` the survey of the sites waiting for its index (no commit)."""
    session.execute(update(Site).where(Site.pending_survey_upload_id == upload_id)
                    .values(survey_upload_id=upload_id, pending_survey_upload_id=None,
                            updated_at=utcnow())
                    .execution_options(synchronize_session=False))


def fail(session: Session, job_id: str, *, error: str, now: datetime | None = None) -> bool:
    """Finish a queued or running job as failed with ``error``, a sentence a user can act on."""
    if not error or not error.strip():
        raise PirqaInputError("a failed job needs an error message", source="error")
    now = now or utcnow()
    return _transition(session, job_id, Job.state.in_(("queued", "running")),
                       {"state": "failed", "error": error.strip(), "finished_at": now})


def cancel(session: Session, job_id: str, *, now: datetime | None = None) -> Job:
    """Cancel a queued or running job; cancelling a cancelled job changes nothing.

    Raises :class:`JobStateError` for a job that already succeeded or failed.
    """
    now = now or utcnow()
    if not _transition(session, job_id, Job.state.in_(("queued", "running")),
                       {"state": "cancelled", "finished_at": now}):
        job = _require(session, job_id)
        if job.state != "cancelled":
            raise JobStateError(f"job {job_id} has already {job.state} and cannot be cancelled",
                                source="job_id")
    return _require(session, job_id)


def retry(session: Session, job_id: str, *, now: datetime | None = None) -> Job:
    """Queue a failed or cancelled job again with its attempts reset.

    Raises :class:`JobStateError` for a job that is queued, running or succeeded.
    """
    if not _transition(session, job_id, Job.state.in_(("failed", "cancelled")), {
        "state": "queued", "attempts": 0, "error": None, "stage": None, "progress": 0.0,
        "started_at": None, "finished_at": None, "heartbeat_at": None, "enqueued_at": None,
        "task_id": None,
    }):
        job = _require(session, job_id)
        raise JobStateError(f"job {job_id} is {job.state}; only failed or cancelled jobs can "
                            "be retried", source="job_id")
    return _require(session, job_id)


def requeue(session: Session, job_id: str, *, now: datetime | None = None) -> str:
    """Put a lost job (running without heartbeat) back in the queue; return its new state.

    The reconciler calls this for the running jobs :func:`list_stale` returns, then enqueues
    the job again. A job that has used up its attempts is failed instead ("failed" returned).
    A job in any other state is left alone and its state returned.
    """
    now = now or utcnow()
    if _transition(session, job_id, and_(Job.state == "running",
                                         Job.attempts >= Job.max_attempts), {
        "state": "failed", "finished_at": now,
        "error": "The worker running this job stopped answering on each of its attempts; "
                 "check the input and retry it.",
    }):
        return "failed"
    _transition(session, job_id, Job.state == "running",
                {"state": "queued", "enqueued_at": None, "heartbeat_at": None})
    return _require(session, job_id).state


def list_stale(session: Session, *, now: datetime | None = None, lost_after_s: float,
               queued_lost_after_s: float | None = None) -> Sequence[Job]:
    """Return jobs whose message seems lost, oldest first.

    Those are queued jobs never enqueued or enqueued more than ``queued_lost_after_s`` (default
    ``lost_after_s``) ago, and running jobs without a heartbeat for ``lost_after_s``. Enqueuing
    a queued job twice is harmless: :func:`start_attempt` lets only one delivery run it.
    """
    now = now or utcnow()
    run_cut = now - timedelta(seconds=lost_after_s)
    queue_cut = now - timedelta(seconds=lost_after_s if queued_lost_after_s is None
                                else queued_lost_after_s)
    stmt = select(Job).where(or_(
        and_(Job.state == "queued", or_(
            and_(Job.enqueued_at.is_(None), Job.created_at < queue_cut),
            Job.enqueued_at < queue_cut)),
        and_(Job.state == "running", or_(Job.heartbeat_at.is_(None),
                                         Job.heartbeat_at < run_cut)),
    )).order_by(Job.created_at)
    return session.scalars(stmt).all()


def storage_used(session: Session, *, team_id: str) -> tuple[int, int]:
    """Bytes the team stores: (uploads not aborted, artifacts), as the storage quota counts."""
    from pirqa.db.models import Upload

    uploads = session.scalar(select(func.coalesce(func.sum(Upload.size_bytes), 0)).where(
        Upload.team_id == team_id, Upload.state != "aborted")) or 0
    artifacts = session.scalar(select(func.coalesce(func.sum(Artifact.size_bytes), 0)).where(
        Artifact.team_id == team_id)) or 0
    return int(uploads), int(artifacts)


def check_artifact_quota(session: Session, *, job_id: str, name: str, size_bytes: int) -> None:
    """Raise :class:`PirqaInputError` if storing artifact ``name`` of ``size_bytes`` would
    take the job's team over its storage quota (call it before the object is stored; an
    artifact written again counts only what it grows by). The team row stays locked until
    the caller's next commit, so two attempts cannot both take the last bytes."""
    job = _require(session, job_id)
    team = session.scalars(select(Team).where(Team.id == job.team_id)
                           .with_for_update()).first()
    if team is None or team.quota_storage_bytes is None:
        return
    uploads, artifacts = storage_used(session, team_id=team.id)
    used = uploads + artifacts
    before = session.scalar(select(Artifact.size_bytes).where(
        Artifact.job_id == job_id, Artifact.name == name)) or 0
    if used - before + size_bytes > team.quota_storage_bytes:
        session.rollback()
        raise PirqaInputError(
            f"the artifact {name} ({size_bytes} bytes) would exceed the team's storage quota: "
            f"{used} of {team.quota_storage_bytes} bytes are used; delete uploads or jobs you "
            "no longer need, or ask an operator to raise the quota, then retry the job",
            source="quota_storage_bytes")


def put_artifact(session: Session, *, job_id: str, name: str, key: str, content_type: str,
                 size_bytes: int, sha256: str | None = None) -> Artifact:
    """Record (or overwrite, by job and name) an artifact the job stored at ``key``."""
    job = _require(session, job_id)
    now = utcnow()
    art = session.scalars(select(Artifact).where(Artifact.job_id == job_id,
                                                 Artifact.name == name)).first()
    if art is None:
        art = Artifact(job_id=job_id, team_id=job.team_id, name=name, created_at=now)
        session.add(art)
    art.object_key = key
    art.content_type = content_type
    art.size_bytes = int(size_bytes)
    art.sha256 = sha256
    art.created_at = now
    try:
        session.commit()
    except IntegrityError:
        # a concurrent attempt of the same job inserted it first: overwrite that row instead
        session.rollback()
        return put_artifact(session, job_id=job_id, name=name, key=key,
                            content_type=content_type, size_bytes=size_bytes, sha256=sha256)
    return art


def list_artifacts(session: Session, job_id: str) -> Sequence[Artifact]:
    """Return the job's artifacts ordered by name."""
    return session.scalars(select(Artifact).where(Artifact.job_id == job_id)
                           .order_by(Artifact.name)).all()


def is_finished(state: str) -> bool:
    """True for succeeded, failed and cancelled."""
    return state in JOB_FINISHED


# ---------------------------------------------------------------------------------------------
# a survey's COPC index: the ``index`` job of an upload

INDEX_ARTIFACT = "survey.copc.laz"  # the index job's artifact: the survey as COPC
INDEX_CONTENT_TYPE = "application/vnd.laszip+copc"


def index_key(upload_id: str) -> str:
    """The idempotency key of an upload's index job: one index job per upload and team."""
    return f"index:{upload_id}"


def survey_index(session: Session, *, upload_id: str) -> tuple[Job, Artifact | None] | None:
    """The upload's index job and its COPC artifact (None while it has not succeeded, or
    when the upload was COPC already and needed no copy); None when it was never indexed."""
    job = session.scalars(select(Job).where(Job.kind == "index", Job.upload_id == upload_id)
                          .order_by(Job.created_at.desc())).first()
    if job is None:
        return None
    art = session.scalars(select(Artifact).where(Artifact.job_id == job.id,
                                                 Artifact.name == INDEX_ARTIFACT)).first() \
        if job.state == "succeeded" else None
    return job, art
