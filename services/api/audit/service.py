"""Record and read audit events. Every write route records one with its change or after it
commits."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from pirqa.db import AuditEvent, utcnow
from services.api.auth.service import Principal


def record(session: Session, *, key: Principal | None, action: str,
           target_type: str | None = None, target_id: str | None = None,
           team_id: str | None = None, actor: str | None = None,
           details: dict[str, Any] | None = None, commit: bool = True) -> AuditEvent:
    """Add (and commit) one event; ``team_id`` defaults to the caller's team.

    ``commit=False`` leaves it in the session's transaction, to commit with the change it
    records."""
    event = AuditEvent(team_id=team_id or (key.team_id if key else None),
                       api_key_id=key.key_id if key else None,
                       actor=actor or (key.actor if key else None), action=action,
                       target_type=target_type, target_id=target_id,
                       client_addr=key.client_addr if key else None,
                       details=dict(details or {}), created_at=utcnow())
    session.add(event)
    if commit:
        session.commit()
    return event


def events_query(*, team_id: str | None, action: str | None, target_id: str | None,
                 since: datetime | None) -> Select:
    """Audit events, newest first."""
    stmt = select(AuditEvent)
    if team_id:
        stmt = stmt.where(AuditEvent.team_id == team_id)
    if action:
        stmt = stmt.where(AuditEvent.action == action)
    if target_id:
        stmt = stmt.where(AuditEvent.target_id == target_id)
    if since is not None:
        since = since if since.tzinfo is not None else since.replace(tzinfo=UTC)
        stmt = stmt.where(AuditEvent.created_at >= since)
    return stmt.order_by(AuditEvent.created_at.desc(), AuditEvent.id)
