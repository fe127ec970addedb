from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from pirqa.db import ModelVersion
from services.api.audit import service as audit
from services.api.deps import CurrentKey, SessionDep, require_operator
from services.api.errors import COMMON_ERRORS, MAX_OFFSET, Conflict, error_responses, not_found
from services.api.models import service
from services.api.models.schemas import ModelVersionPublic

router = APIRouter(tags=["models"], responses=error_responses(*COMMON_ERRORS, 403, 404))


def _get(session, key, model_id: str) -> ModelVersion:
    row = service.get(session, team_id=key.team_id, model_id=model_id)
    if row is None:
        raise not_found("model version", model_id)
    return row


@router.get("/v1/models", response_model=list[ModelVersionPublic])
def list_models(key: CurrentKey, session: SessionDep,
                state: Literal["candidate", "active", "retired"] | None = None,
                limit: Annotated[int, Query(ge=1, le=1000)] = 100,
                offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0) -> list[ModelVersion]:
    """List the model versions the team can use (its own and the institution's)."""
    return service.list_models(session, team_id=key.team_id, state=state, limit=limit,
                               offset=offset)


@router.get("/v1/models/{model_id}", response_model=ModelVersionPublic)
def read_model(model_id: str, key: CurrentKey, session: SessionDep) -> ModelVersion:
    """Return one model version with its metrics and manifest."""
    return _get(session, key, model_id)


@router.post("/v1/models/{model_id}/promote", response_model=ModelVersionPublic,
             responses=error_responses(409))
def promote_model(model_id: str, key: CurrentKey, session: SessionDep) -> ModelVersion:
    """Make a version active (operators only); the active one of that name retires."""
    row = _get(session, key, model_id)
    require_operator(key)
    was = row.state
    try:
        row = service.promote(session, model=row)
    except service.ModelStateError as exc:
        raise Conflict(exc.message) from None
    if was != row.state:
        audit.record(session, key=key, action="model.promote", target_type="model_version",
                     target_id=row.id, team_id=row.team_id or key.team_id,
                     details={"name": row.name, "was": was})
    return row


@router.post("/v1/models/{model_id}/retire", response_model=ModelVersionPublic)
def retire_model(model_id: str, key: CurrentKey, session: SessionDep) -> ModelVersion:
    """Retire a version (operators only)."""
    row = _get(session, key, model_id)
    require_operator(key)
    was = row.state
    row = service.retire(session, model=row)
    if was != row.state:
        audit.record(session, key=key, action="model.retire", target_type="model_version",
                     target_id=row.id, team_id=row.team_id or key.team_id,
                     details={"name": row.name, "was": was})
    return row
