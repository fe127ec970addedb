"""``pirqa admin``: bootstrap teams and API keys, and migrate the database.

``pirqa admin create-team NAME``, ``pirqa admin create-key --team NAME --role ROLE`` (the key
is the last line printed, and is shown only this once) and ``pirqa admin migrate``. They act on
the database of the settings (``PIRQA_DATABASE_URL``, default the embedded SQLite), bringing its
schema up to date first.
"""

from __future__ import annotations

import argparse
import os

from pirqa.errors import PirqaInputError

# the same as pirqa.db.ROLES, written out so that building the CLI does not import SQLAlchemy
ROLES = ("operator", "member", "viewer")


def migrate(url: str) -> None:
    """Bring the database at ``url`` to the newest schema."""
    from pirqa.db import init_db

    init_db(url)


def create_team(url: str, name: str) -> tuple[str, str]:
    """Create a team in the database at ``url``; return (id, name)."""
    from pirqa.db import make_engine, make_sessionmaker
    from services.api.teams import service as teams

    migrate(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            team = teams.create(session, name=name)
            _audit(session, action="team.create", team_id=team.id, target_type="team",
                   target_id=team.id, details={"name": team.name})
            return team.id, team.name
    finally:
        engine.dispose()


def _audit(session, *, action: str, team_id: str, target_type: str, target_id: str,
           details: dict) -> None:
    """Record what the CLI did, as the API records its own changes (actor ``cli:<user>``)."""
    import getpass

    from pirqa.db import AuditEvent

    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = str(os.getuid())
    session.add(AuditEvent(team_id=team_id, actor=f"cli:{user}", action=action,
                           target_type=target_type, target_id=target_id, details=details))
    session.commit()


def create_key(url: str, *, team: str, role: str, name: str | None = None) -> tuple[str, str]:
    """Create an API key for the team named ``team``; return (key id, key)."""
    from pirqa.db import make_engine, make_sessionmaker
    from services.api.auth import service as keys
    from services.api.teams import service as teams

    if role not in ROLES:
        raise PirqaInputError(f"unknown role {role!r}; use one of {', '.join(ROLES)}",
                              source="--role")
    migrate(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            row = teams.get_by_name(session, name=team)
            if row is None:
                raise PirqaInputError(f"no team named {team!r}; create it first with "
                                      f"'pirqa admin create-team {team}'", source="--team")
            key, token = keys.create(session, team_id=row.id, role=role, name=name,
                                     commit=False)
            _audit(session, action="key.create", team_id=row.id, target_type="api_key",
                   target_id=key.id, details={"prefix": key.prefix, "role": role})
            return key.id, token
    finally:
        engine.dispose()


def register(sub) -> None:
    p = sub.add_parser("admin", help="create teams and API keys, migrate the database")
    asub = p.add_subparsers(dest="admin_command", metavar="ACTION")
    asub.required = True

    t = asub.add_parser("create-team", help="create a team")
    t.add_argument("name")
    t.set_defaults(func=_run_create_team)

    k = asub.add_parser("create-key", help="create an API key (printed once, on the last line)")
    k.add_argument("--team", required=True, help="the team's name")
    k.add_argument("--role", required=True, choices=ROLES)
    k.add_argument("--name", default=None, help="a label for the key")
    k.set_defaults(func=_run_create_key)

    m = asub.add_parser("migrate", help="bring the database schema up to date")
    m.set_defaults(func=_run_migrate)


def _url() -> str:
    from pirqa.config import get_settings

    return get_settings().database_url


def _run_create_team(args: argparse.Namespace) -> int:
    team_id, name = create_team(_url(), args.name)
    print(f"created team {name!r} with id {team_id}")
    return 0


def _run_create_key(args: argparse.Namespace) -> int:
    key_id, token = create_key(_url(), team=args.team, role=args.role, name=args.name)
    print(f"created {args.role} key {key_id} for team {args.team!r}; it is shown only once:")
    print(token)
    return 0


def _run_migrate(args: argparse.Namespace) -> int:
    from pirqa.config import get_settings

    url = get_settings().database_url
    migrate(url)
    print("database schema is up to date")
    return 0
