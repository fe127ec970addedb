"""Model versions. ``create`` is for the trainer (it registers what a training job made)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session

from pirqa.db import ModelVersion, utcnow
from pirqa.errors import PirqaInputError


class ModelStateError(PirqaInputError):
    """A promotion or retirement the model's state does not allow."""


def _visible(team_id: str) -> Any:
    return or_(ModelVersion.team_id == team_id, ModelVersion.team_id.is_(None))


def get(session: Session, *, team_id: str, model_id: str) -> ModelVersion | None:
    """The model version if the team may see it (its own or the institution's)."""
    row = session.get(ModelVersion, model_id)
    if row is None or (row.team_id is not None and row.team_id != team_id):
        return None
    return row


def list_models(session: Session, *, team_id: str, state: str | None, limit: int,
                offset: int) -> list[ModelVersion]:
    stmt = select(ModelVersion).where(_visible(team_id))
    if state:
        stmt = stmt.where(ModelVersion.state == state)
    return list(session.scalars(stmt.order_by(ModelVersion.created_at.desc(), ModelVersion.id)
                                .limit(limit).offset(offset)))


def create(session: Session, *, team_id: str | None, name: str, parent_id: str | None = None,
           metrics: dict[str, Any] | None = None, manifest: dict[str, Any] | None = None,
           checkpoint_key: str | None = None, job_id: str | None = None) -> ModelVersion:
    """Register a candidate model version."""
    row = ModelVersion(team_id=team_id, name=name, parent_id=parent_id, state="candidate",
                       metrics=dict(metrics or {}), manifest=dict(manifest or {}),
                       checkpoint_key=checkpoint_key, job_id=job_id, created_at=utcnow())
    session.add(row)
    session.commit()
    return row


def promote(session: Session, *, model: ModelVersion) -> ModelVersion:
    """Make the version active; the previously active one of that name and owner retires."""
    if model.state == "retired":
        raise ModelStateError(f"model version {model.id} is retired; train or register a new "
                              "one instead of promoting it again", source="model_id")
    if model.state == "active":
        return model
    now = utcnow()
    owner = (ModelVersion.team_id.is_(None) if model.team_id is None
             else ModelVersion.team_id == model.team_id)
    session.execute(update(ModelVersion).where(owner, ModelVersion.name == model.name,
                                               ModelVersion.state == "active")
                    .values(state="retired", retired_at=now)
                    .execution_options(synchronize_session=False))
    model.state, model.promoted_at = "active", now
    session.commit()
    session.refresh(model)
    return model


def retire(session: Session, *, model: ModelVersion) -> ModelVersion:
    if model.state != "retired":
        model.state, model.retired_at = "retired", utcnow()
        session.commit()
    return model


def active(session: Session, *, team_id: str, name: str) -> ModelVersion | None:
    """The team's active version of ``name``, else the institution's."""
    rows = session.scalars(select(ModelVersion).where(
        _visible(team_id), ModelVersion.name == name, ModelVersion.state == "active"))
    best = None
    for row in rows:
        if row.team_id is not None:
            return row
        best = row
    return best
