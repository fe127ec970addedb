"""Which trainings are due: the database side of the trainer (no torch here).

The beat entry (``pirqa.maintenance.schedule_training``) calls :func:`submit_due_trainings`:
for each scope (every team, and the institution's shared model when teams opted in) whose
structures have at least ``min_new`` projections its last model has not seen, it submits one
``train`` job that fine-tunes from the active version, through :func:`pirqa.jobs.create_job`
with an Idempotency-Key made from the data manifest and :func:`pirqa.queue.send.enqueue_job`. Two
beats that see the same data find the first one's job by its key and send nothing; a scope
with a training still queued or running gets no second one. A training that failed, was
cancelled or was lost freed its key and its version failed (:mod:`pirqa.versions`), so the
next beat submits the same images again: retraining never stalls.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from pirqa import versions
from pirqa.db import Artifact, Job, ModelVersion, Team
from services.trainer.training import (
    MCOP_NAME,
    ImageSource,
    idempotency_key,
    latest_images,
    new_structures,
)

log = logging.getLogger("pirqa.trainer")


def current_images(session: Session, team_ids: Sequence[str]) -> list[ImageSource]:
    """The newest succeeded projection of each structure of ``team_ids``."""
    if not team_ids:
        return []
    rows = session.execute(
        select(Job.id, Job.team_id, Job.structure_id, Job.finished_at, Artifact.object_key,
               Artifact.sha256)
        .join(Artifact, Artifact.job_id == Job.id)
        .where(Job.team_id.in_(list(team_ids)), Job.kind == "project",
               Job.state == "succeeded", Job.structure_id.is_not(None),
               Artifact.name == MCOP_NAME)).all()
    return latest_images(rows)


def last_version(session: Session, owner: str | None) -> ModelVersion | None:
    """The scope's newest version whose training finished (a rejected candidate saw its data
    too; a failed, cancelled or lost one saw nothing: :func:`pirqa.versions.last_trained`)."""
    return versions.last_trained(session, owner)


@dataclass(frozen=True)
class DueTraining:
    scope: str  # team | shared
    team_id: str  # the team whose job it is (for shared: the first opted-in team)
    images: list[ImageSource]
    new: int
    idempotency_key: str


def due_trainings(session: Session, *, min_new: int, shared_teams: Sequence[str] = (),
                  teams: Sequence[str] | None = None) -> list[DueTraining]:
    """The scopes with at least ``min_new`` new structures since their last model (of
    ``teams`` only, when given)."""
    due: list[DueTraining] = []
    stmt = select(Team.id).order_by(Team.id)
    if teams is not None:
        stmt = stmt.where(Team.id.in_(list(teams)))
    scopes: list[tuple[str, str, str | None, list[str]]] = [
        ("team", t, t, [t]) for t in session.scalars(stmt)]
    existing = set(session.scalars(select(Team.id).where(Team.id.in_(list(shared_teams)))))
    shared = [t for t in shared_teams if t in existing]
    if shared:
        scopes.append(("shared", shared[0], None, shared))
    for scope, team_id, owner, sources in scopes:
        images = current_images(session, sources)
        last = last_version(session, owner)
        new = new_structures(images, last.manifest if last is not None else None)
        if len(new) >= min_new and images:
            due.append(DueTraining(scope, team_id, images, len(new),
                                   idempotency_key(scope, images)))
    return due


def _training_in_flight(session: Session, team_id: str, scope: str) -> bool:
    jobs = session.scalars(select(Job).where(Job.team_id == team_id, Job.kind == "train",
                                             Job.state.in_(("queued", "running"))))
    return any((j.params or {}).get("scope", "team") == scope for j in jobs)


def submit_due_trainings(session: Session, *, min_new: int, shared_teams: Sequence[str] = (),
                         params: dict[str, Any] | None = None, max_attempts: int = 3,
                         teams: Sequence[str] | None = None) -> list[str]:
    """Submit one ``train`` job per due scope; return the ids of the jobs sent now."""
    from pirqa.jobs import create_job, find_by_idempotency_key, mark_enqueued
    from pirqa.queue.send import enqueue_job

    sent: list[str] = []
    lost = versions.settle_lost(session)  # their images and keys are free again
    if lost:
        log.info("failed %d model versions whose training ended without them", len(lost))
    for plan in due_trainings(session, min_new=min_new, shared_teams=shared_teams,
                              teams=teams):
        if find_by_idempotency_key(session, team_id=plan.team_id,
                                   idempotency_key=plan.idempotency_key) is not None:
            continue  # this data set was submitted already
        if _training_in_flight(session, plan.team_id, plan.scope):
            continue  # the next beat after it finishes sees the data again
        job_params = {**(params or {}), "scope": plan.scope, "init_from": "active",
                      "data": [i.id for i in plan.images]}
        job = create_job(session, team_id=plan.team_id, kind="train", params=job_params,
                         idempotency_key=plan.idempotency_key, max_attempts=max_attempts)
        if job.enqueued_at is not None or job.state != "queued":
            continue  # a concurrent beat created and sent it
        job_id = job.id
        task_id = enqueue_job(job_id, "train")
        mark_enqueued(session, job_id, task_id=task_id)
        log.info("scheduled training %s for %s %s (%d new structures)", job_id, plan.scope,
                 plan.team_id, plan.new)
        sent.append(job_id)
    return sent
