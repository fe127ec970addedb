"""Teams, their API keys (list, create, revoke, rotate), usage and quotas."""
from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter

from pirqa.db import ApiKey, Team, utcnow
from services.api.audit import service as audit
from services.api.auth import service as keys
from services.api.deps import CurrentKey, OperatorKey, Principal, SessionDep, require_writer
from services.api.errors import COMMON_ERRORS, Conflict, Forbidden, error_responses, not_found
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.quotas import usage
from services.api.teams import service
from services.api.teams.schemas import (
    KeyCreate,
    KeyCreated,
    KeyPublic,
    KeyRotate,
    Me,
    TeamCreate,
    TeamPublic,
    TeamUpdate,
    UsagePublic,
)

router = APIRouter(tags=["teams"], responses=error_responses(*COMMON_ERRORS, 403))


def _created(row: ApiKey, token: str) -> KeyCreated:
    return KeyCreated(**KeyPublic.model_validate(row).model_dump(), key=token)


def _usage(session, team: Team) -> UsagePublic:
    u = usage(session, team_id=team.id)
    return UsagePublic(team_id=team.id, storage_bytes=u.storage_bytes,
                       upload_bytes=u.upload_bytes, artifact_bytes=u.artifact_bytes,
                       queued_jobs=u.queued_jobs, running_jobs=u.running_jobs,
                       quota_storage_bytes=team.quota_storage_bytes,
                       quota_running_jobs=team.quota_running_jobs,
                       quota_queued_jobs=team.quota_queued_jobs)


def _team(session, team_id: str) -> Team:
    team = service.get(session, team_id=team_id)
    if team is None:
        raise not_found("team", team_id)
    return team


def _own_key(session, key: Principal, key_id: str) -> ApiKey:
    row = keys.get(session, team_id=key.team_id, key_id=key_id)
    if row is None:
        raise not_found("key", key_id)
    require_writer(key)
    return row


# ------------------------------------------------------------------------- the caller's team


@router.get("/v1/me", response_model=Me)
def read_me(key: CurrentKey, session: SessionDep) -> Me:
    """Return the caller's team and key."""
    team = session.get(Team, key.team_id)
    row = session.get(ApiKey, key.key_id)
    return Me(team=TeamPublic.model_validate(team), key=KeyPublic.model_validate(row))


@router.get("/v1/usage", response_model=UsagePublic)
def read_usage(key: CurrentKey, session: SessionDep) -> UsagePublic:
    """Return the caller's team's storage and jobs against its quotas."""
    return _usage(session, _team(session, key.team_id))


@router.get("/v1/keys", response_model=Page[KeyPublic], responses=LINK_HEADER)
def list_my_keys(key: CurrentKey, session: SessionDep, paging: PagingDep) -> dict:
    """List the keys of the caller's team, oldest first (prefixes only, never the keys)."""
    return paging.rows(session, keys.keys_query(team_id=key.team_id))


@router.post("/v1/keys/{key_id}/revoke", response_model=KeyPublic,
             responses=error_responses(404))
def revoke_key(key_id: str, key: CurrentKey, session: SessionDep) -> ApiKey:
    """Revoke a key of the team now: its next request fails. Members revoke member and
    viewer keys (and their own); operators any key of their team."""
    row = _own_key(session, key, key_id)
    if row.role == "operator" and not key.is_operator and row.id != key.key_id:
        raise Forbidden("only an operator can revoke an operator key")
    revoked = keys.revoke(session, key=row)
    if revoked:
        audit.record(session, key=key, action="key.revoke", target_type="api_key",
                     target_id=row.id, details=_revoked_details(row, revoked))
    return row


def _revoked_details(row: ApiKey, revoked: list[ApiKey]) -> dict[str, object]:
    return {"prefix": row.prefix, "role": row.role,
            "successors_revoked": [k.prefix for k in revoked if k.id != row.id]}


@router.post("/v1/keys/{key_id}/rotate", response_model=KeyCreated, status_code=201,
             responses=error_responses(404, 409, 422))
def rotate_key(key_id: str, key: CurrentKey, session: SessionDep,
               body: KeyRotate | None = None) -> KeyCreated:
    """Replace a key by a new one (shown once); the old one is revoked at once, or keeps
    working for ``overlap_s`` seconds. A key rotates itself; operators rotate any key of
    their team."""
    row = _own_key(session, key, key_id)
    if row.id != key.key_id and not key.is_operator:
        raise Forbidden("a key can rotate only itself; ask an operator to rotate another key")
    if not keys.is_active(row):
        raise Conflict(f"key {row.prefix}… is revoked or expired and cannot be rotated")
    if keys.was_rotated(session, key=row):
        raise Conflict(f"key {row.prefix}… was rotated already and ends with its overlap; "
                       "rotate the key that replaced it (a key rotates once)")
    overlap = body.overlap_s if body is not None else 0
    new, token = keys.rotate(session, key=row, overlap_s=overlap)
    audit.record(session, key=key, action="key.rotate", target_type="api_key",
                 target_id=row.id, details={"new_key_id": new.id, "new_prefix": new.prefix,
                                            "overlap_s": overlap})
    return _created(new, token)


# ------------------------------------------------------------------------- the institution


@router.get("/v1/teams", response_model=Page[TeamPublic], responses=LINK_HEADER)
def list_teams(_key: OperatorKey, session: SessionDep, paging: PagingDep) -> dict:
    """List every team by name (operators only)."""
    return paging.rows(session, service.teams_query())


@router.post("/v1/teams", response_model=TeamPublic, status_code=201,
             responses=error_responses(409, 422))
def create_team(body: TeamCreate, key: OperatorKey, session: SessionDep) -> Team:
    """Create a team (operators only)."""
    try:
        team = service.create(session, name=body.name)
    except service.TeamExistsError as exc:
        raise Conflict(exc.message) from None
    audit.record(session, key=key, action="team.create", target_type="team",
                 target_id=team.id, team_id=team.id, details={"name": team.name})
    return team


@router.get("/v1/teams/{team_id}", response_model=TeamPublic, responses=error_responses(404))
def read_team(team_id: str, _key: OperatorKey, session: SessionDep) -> Team:
    """Return one team (operators only)."""
    return _team(session, team_id)


@router.patch("/v1/teams/{team_id}", response_model=TeamPublic,
              responses=error_responses(404, 422))
def update_team(team_id: str, body: TeamUpdate, key: OperatorKey, session: SessionDep) -> Team:
    """Set a team's quotas (operators only); null removes a limit."""
    team = _team(session, team_id)
    changes = body.model_dump(exclude_unset=True)
    for name, value in changes.items():
        setattr(team, name, value)
    session.commit()
    audit.record(session, key=key, action="team.quota", target_type="team", target_id=team.id,
                 team_id=team.id, details=changes)
    return team


@router.get("/v1/teams/{team_id}/usage", response_model=UsagePublic,
            responses=error_responses(404))
def read_team_usage(team_id: str, _key: OperatorKey, session: SessionDep) -> UsagePublic:
    """Return a team's storage and jobs against its quotas (operators only)."""
    return _usage(session, _team(session, team_id))


@router.get("/v1/teams/{team_id}/keys", response_model=Page[KeyPublic],
            responses={**error_responses(404), **LINK_HEADER})
def list_team_keys(team_id: str, _key: OperatorKey, session: SessionDep,
                   paging: PagingDep) -> dict:
    """List a team's keys, oldest first (operators only; prefixes only)."""
    return paging.rows(session, keys.keys_query(team_id=_team(session, team_id).id))


@router.post("/v1/teams/{team_id}/keys", response_model=KeyCreated, status_code=201,
             responses=error_responses(404, 422))
def create_key(team_id: str, body: KeyCreate, key: OperatorKey,
               session: SessionDep) -> KeyCreated:
    """Create an API key for a team (operators only); the key is in the answer, once."""
    team = _team(session, team_id)
    expires = (utcnow() + timedelta(days=body.expires_in_days)
               if body.expires_in_days is not None else None)
    row, token = keys.create(session, team_id=team.id, role=body.role, name=body.name,
                             expires_at=expires)
    audit.record(session, key=key, action="key.create", target_type="api_key",
                 target_id=row.id, team_id=team.id,
                 details={"prefix": row.prefix, "role": row.role,
                          "expires_at": expires.isoformat() if expires else None})
    return _created(row, token)


@router.post("/v1/teams/{team_id}/keys/{key_id}/revoke", response_model=KeyPublic,
             responses=error_responses(404))
def revoke_team_key(team_id: str, key_id: str, key: OperatorKey,
                    session: SessionDep) -> ApiKey:
    """Revoke any team's key (operators only)."""
    team = _team(session, team_id)
    row = keys.get(session, team_id=team.id, key_id=key_id)
    if row is None:
        raise not_found("key", key_id)
    revoked = keys.revoke(session, key=row)
    if revoked:
        audit.record(session, key=key, action="key.revoke", target_type="api_key",
                     target_id=row.id, team_id=team.id, details=_revoked_details(row, revoked))
    return row
