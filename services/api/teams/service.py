from __future__ import annotations

import re

from sqlalchemy import Select, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from pirqa.db import Team, utcnow
from pirqa.errors import PirqaInputError

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9 ._-]{0,99}")


class TeamExistsError(PirqaInputError):
    """A team with that name exists already."""


def get_by_name(session: Session, *, name: str) -> Team | None:
    return session.scalars(select(Team).where(Team.name == name)).first()


def get(session: Session, *, team_id: str) -> Team | None:
    return session.get(Team, team_id)


def teams_query() -> Select:
    """Every team by name (unique)."""
    return select(Team).order_by(Team.name)


def create(session: Session, *, name: str) -> Team:
    """Create a team; names are 1-100 letters, digits, spaces, dots, dashes or underscores."""
    name = name.strip()
    if not _NAME.fullmatch(name):
        raise PirqaInputError(f"{name!r} is not a usable team name: use 1 to 100 letters, "
                              "digits, spaces, '.', '-' or '_', starting with a letter or digit",
                              source="name")
    if get_by_name(session, name=name) is not None:
        raise TeamExistsError(f"a team named {name!r} exists already", source="name")
    team = Team(name=name, created_at=utcnow())
    session.add(team)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise TeamExistsError(f"a team named {name!r} exists already", source="name") from None
    return team
