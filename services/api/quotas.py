"""Per-team quotas: storage bytes (413), queued jobs (429); operators set them on the team.

Storage counts the declared size of every upload that is not aborted (an upload in progress
reserves its size when it is created) plus the artifacts the team's jobs produced. The check
and the new upload row happen under a lock on the team's row, so that concurrent creates
cannot both slip under the limit; a team without that quota takes no lock. The running-jobs
quota is enforced where jobs start (:func:`pirqa.jobs.start_attempt`): a job over it stays
queued until a slot frees.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from pirqa.db import Job, Team
from pirqa.jobs import storage_used
from services.api.errors import ApiError, TooLarge


@dataclass(frozen=True)
class Usage:
    storage_bytes: int
    upload_bytes: int
    artifact_bytes: int
    queued_jobs: int
    running_jobs: int


def usage(session: Session, *, team_id: str) -> Usage:
    uploads, artifacts = storage_used(session, team_id=team_id)
    counts = dict(session.execute(select(Job.state, func.count()).where(
        Job.team_id == team_id, Job.state.in_(("queued", "running"))).group_by(Job.state)).all())
    return Usage(storage_bytes=int(uploads) + int(artifacts), upload_bytes=int(uploads),
                 artifact_bytes=int(artifacts), queued_jobs=int(counts.get("queued", 0)),
                 running_jobs=int(counts.get("running", 0)))


def lock_team(session: Session, *, team_id: str) -> Team | None:
    """Read the team row FOR UPDATE (serialises quota checks of one team; a no-op on SQLite)."""
    return session.scalars(select(Team).where(Team.id == team_id).with_for_update()).first()


def _team_under_quota(session: Session, *, team_id: str, column) -> Team | None:
    """The team row, locked, if it has a quota in ``column``; else None and no lock (a team
    with no limit has nothing to serialise, so its requests never wait on each other). The
    quota is read without a lock first, then again under it."""
    if session.scalar(select(column).where(Team.id == team_id)) is None:
        return None
    team = lock_team(session, team_id=team_id)
    return team if team is not None and getattr(team, column.key) is not None else None


def check_storage(session: Session, *, team_id: str, adding: int) -> None:
    """Raise 413 if ``adding`` more bytes would take the team over its storage quota."""
    team = _team_under_quota(session, team_id=team_id, column=Team.quota_storage_bytes)
    if team is None:
        return
    used = usage(session, team_id=team_id).storage_bytes
    if used + adding > team.quota_storage_bytes:
        raise TooLarge(f"this upload of {adding} bytes would exceed the team's storage quota: "
                       f"{used} of {team.quota_storage_bytes} bytes are used, "
                       f"{max(0, team.quota_storage_bytes - used)} are free; delete uploads "
                       "or jobs you no longer need, or ask an operator to raise the quota",
                       code="quota_exceeded")


def check_room_for_outputs(session: Session, *, team_id: str) -> None:
    """Raise 413 if the team has used all its storage quota (a job would store artifacts);
    the worker checks each artifact's size again before storing it
    (:func:`pirqa.jobs.check_artifact_quota`)."""
    team = _team_under_quota(session, team_id=team_id, column=Team.quota_storage_bytes)
    if team is None:
        return
    used = usage(session, team_id=team_id).storage_bytes
    if used >= team.quota_storage_bytes:
        raise TooLarge(f"the team has no storage left for the job's outputs: {used} of "
                       f"{team.quota_storage_bytes} bytes are used; delete uploads or jobs you "
                       "no longer need, or ask an operator to raise the quota",
                       code="quota_exceeded")


def check_jobs(session: Session, *, team_id: str, retry_after_s: int, adding: int = 1) -> None:
    """Raise 429 (with Retry-After) if ``adding`` more queued jobs would take the team over
    its queued-jobs quota."""
    team = _team_under_quota(session, team_id=team_id, column=Team.quota_queued_jobs)
    if team is None:
        return
    queued = usage(session, team_id=team_id).queued_jobs
    if queued + adding > team.quota_queued_jobs:
        these = f"; these {adding} would take it over" if adding > 1 else ""
        raise ApiError(f"the team has {queued} queued jobs, its quota is "
                       f"{team.quota_queued_jobs}{these}; wait for some to start or finish and "
                       "submit again", status_code=429, code="quota_exceeded",
                       headers={"Retry-After": str(retry_after_s)})
