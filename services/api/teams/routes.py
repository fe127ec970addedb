from __future__ import annotations

from fastapi import APIRouter

from pirqa.db import ApiKey, Team
from services.api.auth import service as keys
from services.api.deps import CurrentKey, OperatorKey, SessionDep
from services.api.errors import Conflict, error_responses, not_found
from services.api.teams import service
from services.api.teams.schemas import KeyCreate, KeyCreated, KeyPublic, Me, TeamCreate, TeamPublic

router = APIRouter(tags=["teams"], responses=error_responses(401, 403))


@router.get("/v1/me", response_model=Me)
def read_me(key: CurrentKey, session: SessionDep) -> Me:
    """Return the caller's team and key."""
    team = session.get(Team, key.team_id)
    row = session.get(ApiKey, key.key_id)
    return Me(team=TeamPublic.model_validate(team), key=KeyPublic.model_validate(row))


@router.get("/v1/keys", response_model=list[KeyPublic])
def list_my_keys(key: CurrentKey, session: SessionDep) -> list[ApiKey]:
    """List the keys of the caller's team (prefixes only)."""
    return keys.list_keys(session, team_id=key.team_id)


@router.get("/v1/teams", response_model=list[TeamPublic])
def list_teams(_key: OperatorKey, session: SessionDep) -> list[Team]:
    """List every team (operators only)."""
    return service.list_teams(session)


@router.post("/v1/teams", response_model=TeamPublic, status_code=201,
             responses=error_responses(409, 422))
def create_team(body: TeamCreate, _key: OperatorKey, session: SessionDep) -> Team:
    """Create a team (operators only)."""
    try:
        return service.create(session, name=body.name)
    except service.TeamExistsError as exc:
        raise Conflict(exc.message) from None


@router.get("/v1/teams/{team_id}", response_model=TeamPublic, responses=error_responses(404))
def read_team(team_id: str, _key: OperatorKey, session: SessionDep) -> Team:
    """Return one team (operators only)."""
    team = service.get(session, team_id=team_id)
    if team is None:
        raise not_found("team", team_id)
    return team


@router.post("/v1/teams/{team_id}/keys", response_model=KeyCreated, status_code=201,
             responses=error_responses(404, 422))
def create_key(team_id: str, body: KeyCreate, _key: OperatorKey,
               session: SessionDep) -> KeyCreated:
    """Create an API key for a team (operators only); the key is in the answer, once."""
    if service.get(session, team_id=team_id) is None:
        raise not_found("team", team_id)
    row, token = keys.create(session, team_id=team_id, role=body.role, name=body.name)
    return KeyCreated(**KeyPublic.model_validate(row).model_dump(), key=token)
