"""Fixtures shared by the unit and the integration tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine

from pirqa.config import Settings
from pirqa.db import init_db, make_engine


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    """URL of a fresh, migrated SQLite database in the test's folder."""
    url = f"sqlite:///{tmp_path / 'pirqa.db'}"
    init_db(url)
    return url


@pytest.fixture
def sqlite_engine(sqlite_url: str) -> Iterator[Engine]:
    engine = make_engine(sqlite_url)
    yield engine
    engine.dispose()


@pytest.fixture
def embedded_settings(tmp_path: Path) -> Settings:
    """The embedded default (SQLite, local store, local broker) under the test's folder."""
    return Settings.from_env({}, data_dir=tmp_path / "var", part_size=1024,
                             max_upload_bytes=1_000_000, secret_key="test-secret")
