"""Keys are ``pq_<random>``; only their sha256 is stored, with a short prefix to recognise them."""

from __future__ import annotations

import hashlib
import secrets
from datetime import timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from pirqa.db import ROLES, ApiKey, Team, utcnow
from pirqa.errors import PirqaInputError
from services.api.deps import Principal

TOKEN_PREFIX = "pq_"
PREFIX_LEN = 11  # "pq_" + 8 characters: enough to tell keys apart in a listing
# writing last_used_at on every request would make every read a write; once a minute is enough
LAST_USED_RESOLUTION = timedelta(seconds=60)


def hash_token(token: str) -> str:
    """sha256 of the key (the key has 256 random bits, so no salt or slow hash is needed)."""
    return hashlib.sha256(token.encode()).hexdigest()


def create(session: Session, *, team_id: str, role: str, name: str | None = None,
           rotated_from_id: str | None = None) -> tuple[ApiKey, str]:
    """Create a key for the team; return the row and the key itself (shown once)."""
    if role not in ROLES:
        raise PirqaInputError(f"unknown role {role!r}; use one of {', '.join(ROLES)}",
                              source="role")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    key = ApiKey(team_id=team_id, role=role, name=name, prefix=token[:PREFIX_LEN],
                 key_hash=hash_token(token), rotated_from_id=rotated_from_id,
                 created_at=utcnow())
    session.add(key)
    session.commit()
    return key, token


def authenticate(session: Session, *, token: str) -> Principal | None:
    """Return who holds ``token``, or None for an unknown, revoked or expired key."""
    if not token.startswith(TOKEN_PREFIX) or len(token) > 200:
        return None
    row = session.execute(
        select(ApiKey, Team.name).join(Team, Team.id == ApiKey.team_id)
        .where(ApiKey.key_hash == hash_token(token))).first()
    if row is None:
        return None
    key, team_name = row
    now = utcnow()
    if key.revoked_at is not None or (key.expires_at is not None and key.expires_at <= now):
        return None
    if key.last_used_at is None or now - key.last_used_at > LAST_USED_RESOLUTION:
        key.last_used_at = now
        session.commit()
    return Principal(key_id=key.id, prefix=key.prefix, role=key.role, team_id=key.team_id,
                     team_name=team_name)


def list_keys(session: Session, *, team_id: str) -> list[ApiKey]:
    return list(session.scalars(select(ApiKey).where(ApiKey.team_id == team_id)
                                .order_by(ApiKey.created_at)))
