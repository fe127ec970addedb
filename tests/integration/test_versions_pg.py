"""The model-version lifecycle of tests/unit/test_versions.py, on the real PostgreSQL, plus
two promotions of one scope at once (row locks, which SQLite does not have)."""

from __future__ import annotations

import importlib.util
import threading
from pathlib import Path

import pytest
from sqlalchemy import Engine, select

from pirqa import versions
from pirqa.db import ModelVersion, make_sessionmaker

pytestmark = pytest.mark.integration

_spec = importlib.util.spec_from_file_location(
    "unit_test_versions", Path(__file__).parents[1] / "unit" / "test_versions.py")
cases = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cases)

session = cases.session
team_id = cases.team_id
# the same test functions, collected here with db_engine on PostgreSQL
globals().update({name: getattr(cases, name) for name in dir(cases)
                  if name.startswith("test_")})


@pytest.fixture
def db_engine(pg_engine: Engine) -> Engine:
    return pg_engine


def test_concurrent_promotions_leave_one_active_version(db_engine: Engine, session,
                                                        team_id: str) -> None:
    store = cases.Store()
    rows = [cases._trained(session, store, team_id, promote=False, seed=i) for i in range(6)]
    for row in rows:  # rejected by the gate; made promotable candidates for this race
        row.state = versions.CANDIDATE
        row.metrics = {"gate": {"promote": True}}
    session.commit()
    actor = versions.Actor("key:op", team_id=team_id)
    factory = make_sessionmaker(db_engine)
    start = threading.Barrier(len(rows))
    errors: list[BaseException] = []

    def promote(version_id: str) -> None:
        with factory() as s:
            start.wait()
            try:
                versions.promote(s, version_id, actor=actor, read=store.read)
            except BaseException as exc:  # noqa: BLE001 - collected for the assertion
                errors.append(exc)

    threads = [threading.Thread(target=promote, args=(r.id,)) for r in rows]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == []
    with factory() as s:
        states = s.scalars(select(ModelVersion.state).where(ModelVersion.team_id == team_id))
        assert sorted(states) == ["active"] + ["retired"] * 5
