"""The job state machine on the embedded SQLite database."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from pirqa import jobs
from pirqa.db import Job, Team, make_sessionmaker, utcnow
from pirqa.errors import PirqaInputError


@pytest.fixture
def session(sqlite_engine: Engine) -> Session:
    with make_sessionmaker(sqlite_engine)() as s:
        yield s


@pytest.fixture
def team_id(session: Session) -> str:
    team = Team(name="t1")
    session.add(team)
    session.commit()
    return team.id


def _job(session: Session, team_id: str, **kw) -> Job:
    return jobs.create_job(session, team_id=team_id, kind="project", **kw)


def test_happy_path(session: Session, team_id: str) -> None:
    job = _job(session, team_id, params={"pixel_size": 0.02})
    assert (job.state, job.attempts, job.progress, job.params) == ("queued", 0, 0.0,
                                                                  {"pixel_size": 0.02})
    assert jobs.mark_enqueued(session, job.id, task_id="t-1")
    assert jobs.start_attempt(session, job.id, task_id="t-1")
    assert jobs.set_progress(session, job.id, stage="projecting", progress=0.5)
    got = jobs.get_job(session, job.id)
    assert (got.state, got.stage, got.progress, got.attempts) == ("running", "projecting", 0.5, 1)
    assert got.started_at is not None and got.heartbeat_at.tzinfo is not None
    assert jobs.succeed(session, job.id)
    got = jobs.get_job(session, job.id)
    assert (got.state, got.progress, got.finished_at is not None) == ("succeeded", 1.0, True)


def test_duplicate_delivery_does_nothing(session: Session, team_id: str) -> None:
    job = _job(session, team_id)
    assert jobs.start_attempt(session, job.id, task_id="a")
    assert not jobs.start_attempt(session, job.id, task_id="b")
    assert jobs.get_job(session, job.id).task_id == "a"
    jobs.succeed(session, job.id)
    assert not jobs.start_attempt(session, job.id, task_id="c")
    assert jobs.get_job(session, job.id).attempts == 1


def test_stale_running_job_is_taken_over(session: Session, team_id: str) -> None:
    job = _job(session, team_id)
    t0 = utcnow() - timedelta(minutes=10)
    assert jobs.start_attempt(session, job.id, task_id="a", now=t0)
    assert not jobs.start_attempt(session, job.id, task_id="b", stale_after_s=3600)
    assert jobs.start_attempt(session, job.id, task_id="b", stale_after_s=60)
    got = jobs.get_job(session, job.id)
    assert (got.attempts, got.task_id) == (2, "b")


def test_attempt_limit_fails_the_job(session: Session, team_id: str) -> None:
    job = _job(session, team_id, max_attempts=2)
    assert jobs.start_attempt(session, job.id, task_id="x")
    assert jobs.requeue(session, job.id) == "queued"
    assert jobs.start_attempt(session, job.id, task_id="y", now=utcnow() - timedelta(hours=1))
    # the broker redelivers after the second worker died: no third attempt
    assert not jobs.start_attempt(session, job.id, task_id="z", stale_after_s=60)
    got = jobs.get_job(session, job.id)
    assert got.state == "failed" and "maximum number of times" in got.error


def test_requeue_fails_after_the_last_attempt(session: Session, team_id: str) -> None:
    job = _job(session, team_id, max_attempts=1)
    assert jobs.start_attempt(session, job.id, task_id="x")
    assert jobs.requeue(session, job.id) == "failed"
    assert "stopped answering" in jobs.get_job(session, job.id).error


def test_cancel_wins_over_a_late_worker(session: Session, team_id: str) -> None:
    job = _job(session, team_id)
    jobs.start_attempt(session, job.id, task_id="x")
    assert jobs.cancel(session, job.id).state == "cancelled"
    assert jobs.cancel(session, job.id).state == "cancelled"  # idempotent
    assert not jobs.set_progress(session, job.id, stage="s", progress=0.9)
    assert not jobs.heartbeat(session, job.id)
    assert not jobs.succeed(session, job.id)
    assert not jobs.fail(session, job.id, error="late")
    assert jobs.get_job(session, job.id).state == "cancelled"


def test_cancel_finished_and_retry_rules(session: Session, team_id: str) -> None:
    job = _job(session, team_id)
    with pytest.raises(jobs.JobStateError, match="only failed or cancelled"):
        jobs.retry(session, job.id)
    jobs.start_attempt(session, job.id, task_id="x")
    jobs.fail(session, job.id, error="The cloud has no points inside the footprint.")
    with pytest.raises(jobs.JobStateError, match="already failed"):
        jobs.cancel(session, job.id)
    again = jobs.retry(session, job.id)
    assert (again.state, again.attempts, again.error, again.progress) == ("queued", 0, None, 0.0)
    assert jobs.start_attempt(session, job.id, task_id="y")
    jobs.succeed(session, job.id)
    with pytest.raises(jobs.JobStateError, match="succeeded"):
        jobs.retry(session, job.id)
    with pytest.raises(jobs.JobNotFoundError):
        jobs.retry(session, "no-such-job")


def test_idempotency_key_returns_the_same_job(session: Session, team_id: str) -> None:
    a = _job(session, team_id, idempotency_key="k1")
    b = _job(session, team_id, idempotency_key="k1")
    c = _job(session, team_id, idempotency_key="k2")
    other = Team(name="t2")
    session.add(other)
    session.commit()
    d = jobs.create_job(session, team_id=other.id, kind="project", idempotency_key="k1")
    assert a.id == b.id and len({a.id, c.id, d.id}) == 3


def test_bad_arguments(session: Session, team_id: str) -> None:
    with pytest.raises(PirqaInputError, match="unknown job kind"):
        jobs.create_job(session, team_id=team_id, kind="paint")
    job = _job(session, team_id)
    jobs.start_attempt(session, job.id, task_id="x")
    with pytest.raises(PirqaInputError, match="between 0 and 1"):
        jobs.set_progress(session, job.id, stage="s", progress=1.5)
    with pytest.raises(PirqaInputError, match="error message"):
        jobs.fail(session, job.id, error="  ")


def test_list_stale(session: Session, team_id: str) -> None:
    now = utcnow()
    old = now - timedelta(seconds=600)
    never_enqueued = _job(session, team_id)
    fresh = _job(session, team_id)
    lost_running = _job(session, team_id)
    alive = _job(session, team_id)
    done = _job(session, team_id)
    session.query(Job).filter(Job.id.in_([never_enqueued.id, lost_running.id, alive.id,
                                          done.id])).update({"created_at": old})
    session.commit()
    jobs.mark_enqueued(session, fresh.id, task_id="f", now=now)
    jobs.start_attempt(session, lost_running.id, task_id="l", now=old)
    jobs.start_attempt(session, alive.id, task_id="a", now=old)
    jobs.heartbeat(session, alive.id, now=now)
    jobs.start_attempt(session, done.id, task_id="d", now=old)
    jobs.succeed(session, done.id, now=old)
    stale = jobs.list_stale(session, now=now, lost_after_s=120)
    assert {j.id for j in stale} == {never_enqueued.id, lost_running.id}
    later = jobs.list_stale(session, now=now + timedelta(seconds=300), lost_after_s=120)
    assert {j.id for j in later} == {never_enqueued.id, lost_running.id, fresh.id, alive.id}


def test_put_artifact_overwrites_by_name(session: Session, team_id: str) -> None:
    job = _job(session, team_id)
    a = jobs.put_artifact(session, job_id=job.id, name="mcop.npz", key="k/1",
                          content_type="application/octet-stream", size_bytes=10, sha256="a")
    b = jobs.put_artifact(session, job_id=job.id, name="mcop.npz", key="k/2",
                          content_type="application/octet-stream", size_bytes=20, sha256="b")
    jobs.put_artifact(session, job_id=job.id, name="preview.png", key="k/3",
                      content_type="image/png", size_bytes=5)
    arts = jobs.list_artifacts(session, job.id)
    assert a.id == b.id
    assert [(x.name, x.object_key, x.size_bytes, x.team_id) for x in arts] == [
        ("mcop.npz", "k/2", 20, team_id), ("preview.png", "k/3", 5, team_id)]
