from __future__ import annotations

from pathlib import Path

import pytest

from pirqa.config import Settings, get_settings
from pirqa.errors import PirqaInputError


def test_defaults_are_the_embedded_setup(tmp_path: Path) -> None:
    s = Settings.from_env({}, data_dir=tmp_path)
    assert s.database_url == f"sqlite:///{tmp_path / 'pirqa.db'}"
    assert s.embedded_store and s.embedded_broker
    assert s.objects_dir == tmp_path / "objects"
    assert s.part_size == 64 * 1024**2
    assert s.max_upload_bytes == 50 * 10**9
    assert s.presign_ttl_s == 300 and s.job_max_attempts == 3
    assert s.visibility_timeout_s > s.task_time_limit_s >= s.task_soft_time_limit_s


def test_environment_is_parsed_by_type(tmp_path: Path) -> None:
    env = {"PIRQA_DATA_DIR": str(tmp_path), "PIRQA_DATABASE_URL": "postgresql://x@h/db",
           "PIRQA_S3_ENDPOINT": "127.0.0.1:9000", "PIRQA_S3_SECURE": "yes",
           "PIRQA_PART_SIZE": "5_242_880", "PIRQA_BROKER_URL": "redis://127.0.0.1:6379/0"}
    s = Settings.from_env(env)
    assert s.database_url == "postgresql://x@h/db"
    assert s.s3_secure is True and s.part_size == 5 * 1024**2
    assert not s.embedded_store and not s.embedded_broker


@pytest.mark.parametrize(("name", "value", "words"), [
    ("PIRQA_PART_SIZE", "big", "whole number"),
    ("PIRQA_S3_SECURE", "maybe", "true or false"),
    ("PIRQA_JOB_MAX_ATTEMPTS", "0", "positive"),
])
def test_bad_values_name_the_variable(name: str, value: str, words: str) -> None:
    with pytest.raises(PirqaInputError, match=words) as info:
        Settings.from_env({name: value})
    assert info.value.source == name


def test_get_settings_is_built_once(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    get_settings.cache_clear()
    monkeypatch.setenv("PIRQA_DATA_DIR", str(tmp_path))
    try:
        first = get_settings()
        monkeypatch.setenv("PIRQA_DATA_DIR", str(tmp_path / "other"))
        assert get_settings() is first and first.data_dir == tmp_path
    finally:
        get_settings.cache_clear()
