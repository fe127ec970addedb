"""Model versions over the API: thin wrappers of :mod:`pirqa.versions` (the lifecycle lives
there, once, for the API and the trainer alike)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Select
from sqlalchemy.orm import Session

from pirqa import versions
from pirqa.db import ModelVersion, utcnow
from pirqa.storage import ObjectStore

ModelStateError = versions.VersionStateError
ModelForbidden = versions.VersionForbidden


def get(session: Session, *, team_id: str, model_id: str) -> ModelVersion | None:
    """The model version if the team may see it (its own or the institution's)."""
    return versions.visible(session, team_id=team_id, model_id=model_id)


def models_query(*, team_id: str, state: str | None) -> Select:
    """The versions the team can see, newest first."""
    return versions.versions_query(team_id=team_id, state=state)


def create(session: Session, *, team_id: str | None, name: str, parent_id: str | None = None,
           metrics: dict[str, Any] | None = None, manifest: dict[str, Any] | None = None,
           checkpoint_key: str | None = None, job_id: str | None = None) -> ModelVersion:
    """Register a candidate model version (tests and administration; the trainer uses
    :func:`pirqa.versions.start_training`)."""
    row = ModelVersion(team_id=team_id, name=name, parent_id=parent_id,
                       state=versions.CANDIDATE, metrics=dict(metrics or {}),
                       manifest=dict(manifest or {}), checkpoint_key=checkpoint_key,
                       job_id=job_id, created_at=utcnow())
    session.add(row)
    session.commit()
    return row


def promote(session: Session, *, model: ModelVersion, actor: versions.Actor,
            store: ObjectStore) -> ModelVersion:
    """Make the version active (a retired one: a rollback); see :func:`pirqa.versions.promote`."""
    return versions.promote(session, model.id, actor=actor, read=store.get_bytes)


def retire(session: Session, *, model: ModelVersion, actor: versions.Actor) -> ModelVersion:
    return versions.retire(session, model.id, actor=actor)


def active(session: Session, *, team_id: str) -> ModelVersion | None:
    """The version a completion of the team uses now (its own, else the institution's)."""
    return versions.active(session, team_id=team_id)
