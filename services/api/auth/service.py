"""Keys are ``pq_<random>``; only their sha256 is stored, with a short prefix to recognise them.

Lifecycle: a key is created (shown once), optionally with an expiry; it can be listed (prefix
only), revoked (the next request with it fails: every request reads the key's row, nothing is
cached) and rotated. Rotation makes a new key of the same team, role and name, shown once,
and ends the old one: at once by default, or after an overlap of up to
:data:`MAX_ROTATION_OVERLAP_S` seconds (``overlap_s``), so that a fleet of clients can switch
over without an outage. The new key records the one it replaced (``rotated_from_id``) and
the first key of its chain (``lineage_id``).

Lineage (issue 15): a leaked key could rotate itself again and again, each successor a fresh
live key, and revoking the leaked one left them all working. Now revoking a key revokes every
key of its lineage made after it (its successors), a key rotates once (a second rotation of
the same key is refused: a lineage never forks), and a successor inherits its predecessor's
expiry, so no rotation extends a key's life.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from pirqa.db import ROLES, ApiKey, Team, new_id, utcnow
from pirqa.errors import PirqaInputError

TOKEN_PREFIX = "pq_"
PREFIX_LEN = 11  # "pq_" + 8 characters: enough to tell keys apart in a listing
# writing last_used_at on every request would make every read a write; once a minute is enough
LAST_USED_RESOLUTION = timedelta(seconds=60)
MAX_ROTATION_OVERLAP_S = 24 * 3600
MAX_KEY_LIFETIME = timedelta(days=3650)


@dataclass(frozen=True)
class Principal:
    """Who is calling: the key's id, prefix and role, and its team."""

    key_id: str
    prefix: str
    role: str
    team_id: str
    team_name: str
    client_addr: str | None = None

    @property
    def actor(self) -> str:
        """How the audit log names this caller."""
        return f"key:{self.prefix}"

    @property
    def can_write(self) -> bool:
        return self.role in ("operator", "member")

    @property
    def is_operator(self) -> bool:
        return self.role == "operator"


def hash_token(token: str) -> str:
    """sha256 of the key (the key has 256 random bits, so no salt or slow hash is needed)."""
    return hashlib.sha256(token.encode()).hexdigest()


def create(session: Session, *, team_id: str, role: str, name: str | None = None,
           rotated_from: ApiKey | None = None, expires_at: datetime | None = None,
           commit: bool = True) -> tuple[ApiKey, str]:
    """Create a key for the team; return the row and the key itself (shown once)."""
    if role not in ROLES:
        raise PirqaInputError(f"unknown role {role!r}; use one of {', '.join(ROLES)}",
                              source="role")
    now = utcnow()
    if expires_at is not None and not now < expires_at <= now + MAX_KEY_LIFETIME:
        raise PirqaInputError("a key's expiry must lie in the future, within 10 years",
                              source="expires_at")
    token = TOKEN_PREFIX + secrets.token_urlsafe(32)
    key_id = new_id()
    lineage = key_id if rotated_from is None else (rotated_from.lineage_id or rotated_from.id)
    key = ApiKey(id=key_id, team_id=team_id, role=role, name=name, prefix=token[:PREFIX_LEN],
                 key_hash=hash_token(token),
                 rotated_from_id=rotated_from.id if rotated_from is not None else None,
                 lineage_id=lineage, expires_at=expires_at, created_at=now)
    session.add(key)
    if commit:
        session.commit()
    return key, token


def get(session: Session, *, team_id: str, key_id: str) -> ApiKey | None:
    """The team's key ``key_id`` (None for another team's: the API answers 404)."""
    row = session.get(ApiKey, key_id)
    return row if row is not None and row.team_id == team_id else None


def is_active(key: ApiKey, *, now: datetime | None = None) -> bool:
    now = now or utcnow()
    return key.revoked_at is None and (key.expires_at is None or key.expires_at > now)


def successors(session: Session, *, key: ApiKey) -> list[ApiKey]:
    """The keys rotated from ``key``, directly or down the chain, oldest first."""
    children: dict[str | None, list[ApiKey]] = {}
    for row in session.scalars(select(ApiKey).where(
            ApiKey.lineage_id == (key.lineage_id or key.id), ApiKey.id != key.id)):
        children.setdefault(row.rotated_from_id, []).append(row)
    out: list[ApiKey] = []
    todo = [key.id]
    while todo:
        for child in children.pop(todo.pop(), []):
            out.append(child)
            todo.append(child.id)
    return sorted(out, key=lambda k: k.created_at)


def revoke(session: Session, *, key: ApiKey) -> list[ApiKey]:
    """Revoke the key and every key rotated from it, now; return the keys this revoked
    (revoking a revoked key still revokes successors that are live)."""
    now = utcnow()
    revoked = [k for k in [key, *successors(session, key=key)] if k.revoked_at is None]
    for k in revoked:
        k.revoked_at = now
    if revoked:
        session.commit()
    return revoked


def was_rotated(session: Session, *, key: ApiKey) -> bool:
    """True if a key was rotated from ``key`` already."""
    return session.scalar(select(ApiKey.id).where(ApiKey.rotated_from_id == key.id)
                          .limit(1)) is not None


def rotate(session: Session, *, key: ApiKey, overlap_s: int = 0) -> tuple[ApiKey, str]:
    """Replace ``key`` by a new one (returned with its token); the old one ends after
    ``overlap_s`` seconds (0: revoked at once). One transaction: both or neither."""
    if not is_active(key):
        raise PirqaInputError(f"key {key.prefix}… is revoked or expired; a revoked key cannot "
                              "be rotated, ask an operator for a new key", source="key_id")
    if was_rotated(session, key=key):
        raise PirqaInputError(f"key {key.prefix}… was rotated already; rotate the key that "
                              "replaced it (a key rotates once)", source="key_id")
    if not 0 <= overlap_s <= MAX_ROTATION_OVERLAP_S:
        raise PirqaInputError(f"overlap_s must be 0 to {MAX_ROTATION_OVERLAP_S}, got "
                              f"{overlap_s}", source="overlap_s")
    now = utcnow()
    new, token = create(session, team_id=key.team_id, role=key.role, name=key.name,
                        rotated_from=key, expires_at=key.expires_at
                        if key.expires_at is not None and key.expires_at > now else None,
                        commit=False)
    if overlap_s == 0:
        key.revoked_at = now
    else:
        end = now + timedelta(seconds=overlap_s)
        key.expires_at = min(key.expires_at, end) if key.expires_at is not None else end
    session.commit()
    return new, token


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
    if not is_active(key, now=now):
        return None
    if key.last_used_at is None or now - key.last_used_at > LAST_USED_RESOLUTION:
        key.last_used_at = now
        session.commit()
    return Principal(key_id=key.id, prefix=key.prefix, role=key.role, team_id=key.team_id,
                     team_name=team_name)


def keys_query(*, team_id: str) -> Select:
    """A team's keys, oldest first."""
    return (select(ApiKey).where(ApiKey.team_id == team_id)
            .order_by(ApiKey.created_at, ApiKey.id))


def list_keys(session: Session, *, team_id: str) -> list[ApiKey]:
    return list(session.scalars(keys_query(team_id=team_id)))
