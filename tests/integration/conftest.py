"""Fixtures of the integration suite: a fresh PostgreSQL database, the API on it, teams and keys.

Real services only: the machine's PostgreSQL (a database made for this test session and
dropped after it, so parallel runs never collide), a LocalStore in a temporary folder or the
real SeaweedFS S3 server (``seaweed`` in fixtures_services.py). Each test makes its own teams,
so nothing depends on test order.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator

import pytest
from api_helpers import TEST_MAX_UPLOAD, TEST_PART_SIZE, TeamKeys, make_app
from fastapi import FastAPI
from fastapi.testclient import TestClient
from fixtures_services import create_database, drop_database
from sqlalchemy import Engine

from pirqa.config import Settings
from pirqa.db import init_db, make_engine
from pirqa.storage import LocalStore


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``outage`` stop real services: run them after everything else."""
    items.sort(key=lambda item: item.get_closest_marker("outage") is not None)


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    """URL of a fresh, migrated PostgreSQL database for this test session."""
    url = create_database("pirqa_api")
    try:
        init_db(url)
        yield url
    finally:
        drop_database(url)


@pytest.fixture(scope="session")
def pg_engine(pg_url: str) -> Iterator[Engine]:
    engine = make_engine(pg_url)
    yield engine
    engine.dispose()


@pytest.fixture(scope="session")
def api_settings(tmp_path_factory: pytest.TempPathFactory, pg_url: str) -> Settings:
    """Settings of the API under test: Postgres, a local store, the embedded broker folders."""
    root = tmp_path_factory.mktemp("api")
    return Settings.from_env({}, data_dir=root, database_url=pg_url, part_size=TEST_PART_SIZE,
                             max_upload_bytes=TEST_MAX_UPLOAD, secret_key="test-" + root.name,
                             webhook_allow_hosts=("127.0.0.1",))  # the tests' receivers


@pytest.fixture(scope="session")
def local_store(api_settings: Settings) -> LocalStore:
    return LocalStore(api_settings.objects_dir, secret_key=api_settings.secret_key)


@pytest.fixture(scope="session")
def app(api_settings: Settings, local_store: LocalStore, pg_engine: Engine) -> FastAPI:
    return make_app(api_settings, local_store, pg_engine)


@pytest.fixture(scope="session")
def client(app: FastAPI) -> Iterator[TestClient]:
    """An HTTP client of the API on Postgres + LocalStore (server errors are raised)."""
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="session")
def make_team(pg_url: str) -> Callable[..., TeamKeys]:
    """``make_team(roles=("member",))`` creates a team with a key per role, as an admin would."""
    from pirqa.commands.admin import create_key, create_team

    def make(roles: tuple[str, ...] = ("operator", "member", "viewer"),
             url: str | None = None) -> TeamKeys:
        url = url or pg_url
        team_id, name = create_team(url, f"team-{uuid.uuid4().hex[:10]}")
        team = TeamKeys(id=team_id, name=name)
        for role in roles:
            team.keys[role] = create_key(url, team=name, role=role)[1]
        return team

    return make


# the real service processes (SeaweedFS, Redis database, Celery workers + beat): see
# fixtures_services.py
from fixtures_services import live_api, redis_db, seaweed, stack  # noqa: E402, F401, I001
