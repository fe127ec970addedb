"""Model versions: the team's own and the institution's (team_id NULL); operators promote,
retire and roll back (promote a retired version); the institution's shared model is managed
by the institution's operators only (``PIRQA_INSTITUTION_TEAM``)."""
from __future__ import annotations

from typing import Literal

from fastapi import APIRouter

from pirqa import versions
from pirqa.db import ModelVersion
from services.api.deps import CurrentKey, Principal, SessionDep, SettingsDep, StoreDep
from services.api.errors import (
    COMMON_ERRORS,
    Conflict,
    Forbidden,
    error_responses,
    not_found,
)
from services.api.models import service
from services.api.models.schemas import ModelVersionPublic
from services.api.pagination import LINK_HEADER, Page, PagingDep

router = APIRouter(tags=["models"], responses=error_responses(*COMMON_ERRORS, 403, 404))

ModelState = Literal["training", "candidate", "active", "retired", "rejected", "failed"]


def _get(session, key, model_id: str) -> ModelVersion:
    row = service.get(session, team_id=key.team_id, model_id=model_id)
    if row is None:
        raise not_found("model version", model_id)
    return row


def _actor(key: Principal, institution_team: str) -> versions.Actor:
    return versions.Actor(key.actor, team_id=key.team_id, operator=key.is_operator,
                          institution=key.is_operator and bool(institution_team)
                          and key.team_id == institution_team,
                          api_key_id=key.key_id, client_addr=key.client_addr)


@router.get("/v1/models", response_model=Page[ModelVersionPublic], responses=LINK_HEADER)
def list_models(key: CurrentKey, session: SessionDep, paging: PagingDep,
                state: ModelState | None = None) -> dict:
    """List the model versions the team can use (its own and the institution's), newest
    first."""
    return paging.rows(session, service.models_query(team_id=key.team_id, state=state))


@router.get("/v1/models/{model_id}", response_model=ModelVersionPublic)
def read_model(model_id: str, key: CurrentKey, session: SessionDep) -> ModelVersion:
    """Return one model version with its metrics (the gate's judgement) and manifest."""
    return _get(session, key, model_id)


@router.post("/v1/models/{model_id}/promote", response_model=ModelVersionPublic,
             responses=error_responses(409))
def promote_model(model_id: str, key: CurrentKey, session: SessionDep, store: StoreDep,
                  settings: SettingsDep) -> ModelVersion:
    """Make an evaluated or retired version active (operators only); the active one retires.
    Refused (409) without a readable checkpoint matching its checksum or an evaluation."""
    row = _get(session, key, model_id)
    try:
        return service.promote(session, model=row, actor=_actor(key, settings.institution_team),
                               store=store)
    except service.ModelForbidden as exc:
        raise Forbidden(exc.message) from None
    except service.ModelStateError as exc:
        raise Conflict(exc.message) from None


@router.post("/v1/models/{model_id}/retire", response_model=ModelVersionPublic,
             responses=error_responses(409))
def retire_model(model_id: str, key: CurrentKey, session: SessionDep,
                 settings: SettingsDep) -> ModelVersion:
    """Retire a version (operators only); completions then use the next model in line."""
    row = _get(session, key, model_id)
    try:
        return service.retire(session, model=row, actor=_actor(key, settings.institution_team))
    except service.ModelForbidden as exc:
        raise Forbidden(exc.message) from None
    except service.ModelStateError as exc:
        raise Conflict(exc.message) from None
