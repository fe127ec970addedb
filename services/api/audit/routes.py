"""``GET /v1/audit``: the institution's audit log (operators only)."""
from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Query

from services.api.audit import service
from services.api.audit.schemas import AuditEventPublic
from services.api.deps import OperatorKey, SessionDep
from services.api.errors import COMMON_ERRORS, error_responses
from services.api.pagination import LINK_HEADER, Page, PagingDep

router = APIRouter(tags=["audit"], responses=error_responses(*COMMON_ERRORS, 403))


@router.get("/v1/audit", response_model=Page[AuditEventPublic],
            responses={**error_responses(422), **LINK_HEADER})
def list_audit_events(_key: OperatorKey, session: SessionDep, paging: PagingDep,
                      team_id: Annotated[str | None, Query(max_length=36)] = None,
                      action: Annotated[str | None, Query(max_length=64)] = None,
                      target_id: Annotated[str | None, Query(max_length=36)] = None,
                      since: datetime | None = None) -> dict:
    """List audit events, newest first (operators only); filter by team, action, target."""
    return paging.rows(session, service.events_query(team_id=team_id, action=action,
                                                     target_id=target_id, since=since))
