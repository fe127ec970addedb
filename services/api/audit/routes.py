"""``GET /v1/audit``: the institution's audit log (operators only)."""
from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query

from pirqa.db import AuditEvent
from services.api.audit import service
from services.api.audit.schemas import AuditEventPublic
from services.api.deps import OperatorKey, SessionDep
from services.api.errors import COMMON_ERRORS, MAX_OFFSET, error_responses

router = APIRouter(tags=["audit"], responses=error_responses(*COMMON_ERRORS, 403))


@router.get("/v1/audit", response_model=list[AuditEventPublic],
            responses=error_responses(422))
def list_audit_events(_key: OperatorKey, session: SessionDep,
                      team_id: Annotated[str | None, Query(max_length=36)] = None,
                      action: Annotated[str | None, Query(max_length=64)] = None,
                      target_id: Annotated[str | None, Query(max_length=36)] = None,
                      since: datetime | None = None,
                      limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                      offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0) -> list[AuditEvent]:
    """List audit events, newest first (operators only); filter by team, action, target."""
    return service.list_events(session, team_id=team_id, action=action, target_id=target_id,
                               since=since, limit=limit, offset=offset)
