"""``pirqa admin``: bootstrap teams and API keys, and migrate the database.

``pirqa admin create-team NAME``, ``pirqa admin create-key --team NAME --role ROLE`` (the key
is the last line printed, and is shown only this once), ``pirqa admin list-keys --team NAME``,
``pirqa admin revoke-key --team NAME KEY`` (id or prefix) and ``pirqa admin migrate``. They act on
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


def list_keys(url: str, *, team: str) -> list[dict]:
    """The API keys of the team named ``team`` (prefix, role, state; never the key)."""
    from pirqa.db import make_engine, make_sessionmaker
    from services.api.auth import service as keys
    from services.api.teams import service as teams

    migrate(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            row = _team(session, teams, team)
            return [{"id": k.id, "prefix": k.prefix, "role": k.role, "name": k.name or "",
                     "state": "active" if keys.is_active(k) else
                     ("revoked" if k.revoked_at is not None else "expired"),
                     "created_at": k.created_at.isoformat(timespec="seconds")}
                    for k in keys.list_keys(session, team_id=row.id)]
    finally:
        engine.dispose()


def revoke_key(url: str, *, team: str, key: str) -> list[str]:
    """Revoke the team's key with id or prefix ``key`` (and the keys rotated from it); return
    the prefixes revoked now."""
    from pirqa.db import make_engine, make_sessionmaker
    from services.api.auth import service as keys
    from services.api.teams import service as teams

    migrate(url)
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            row = _team(session, teams, team)
            found = [k for k in keys.list_keys(session, team_id=row.id)
                     if key in (k.id, k.prefix)]
            if len(found) != 1:
                raise PirqaInputError(f"team {team!r} has no key with id or prefix {key!r}; "
                                      f"see 'pirqa admin list-keys --team {team}'",
                                      source="KEY")
            revoked = keys.revoke(session, key=found[0])
            _audit(session, action="key.revoke", team_id=row.id, target_type="api_key",
                   target_id=found[0].id, details={"prefix": found[0].prefix,
                                                  "revoked": [k.prefix for k in revoked]})
            return [k.prefix for k in revoked]
    finally:
        engine.dispose()


def _team(session, teams, name: str):
    row = teams.get_by_name(session, name=name)
    if row is None:
        raise PirqaInputError(f"no team named {name!r}; create it first with "
                              f"'pirqa admin create-team {name}'", source="--team")
    return row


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

    ls = asub.add_parser("list-keys", help="list a team's API keys (prefixes, never the keys)")
    ls.add_argument("--team", required=True, help="the team's name")
    ls.set_defaults(func=_run_list_keys)

    rv = asub.add_parser("revoke-key", help="revoke an API key (and the keys rotated from it)")
    rv.add_argument("--team", required=True, help="the team's name")
    rv.add_argument("key", metavar="KEY", help="the key's id or prefix (see list-keys)")
    rv.set_defaults(func=_run_revoke_key)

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


def _run_list_keys(args: argparse.Namespace) -> int:
    rows = list_keys(_url(), team=args.team)
    for k in rows:
        print(f"{k['prefix']}  {k['id']}  {k['role']:<8} {k['state']:<7} {k['created_at']}  "
              f"{k['name']}")
    if not rows:
        print(f"team {args.team!r} has no API keys")
    return 0


def _run_revoke_key(args: argparse.Namespace) -> int:
    revoked = revoke_key(_url(), team=args.team, key=args.key)
    print(f"revoked {', '.join(revoked)}" if revoked else f"{args.key} was revoked already")
    return 0


def _run_migrate(args: argparse.Namespace) -> int:
    from pirqa.config import get_settings

    url = get_settings().database_url
    migrate(url)
    print("database schema is up to date")
    return 0
