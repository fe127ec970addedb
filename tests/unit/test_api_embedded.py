"""The API on the embedded default: SQLite, a local-folder store, no servers."""

from __future__ import annotations

import hashlib

import pytest
from fastapi.testclient import TestClient

from pirqa import jobs
from pirqa.commands.admin import create_key, create_team
from pirqa.config import Settings
from pirqa.db import init_db, make_engine, make_sessionmaker
from pirqa.storage import LocalStore, artifact_key

FOOTPRINT = {"type": "FeatureCollection", "features": [{
    "type": "Feature", "properties": {"expected_height_m": 1.5},
    "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [3, 0], [3, 2], [0, 2], [0, 0]]]}}]}


@pytest.fixture
def embedded(embedded_settings: Settings):
    from services.api.main import create_app

    init_db(embedded_settings.database_url)
    app = create_app(embedded_settings)
    with TestClient(app) as client:
        yield embedded_settings, app, client
    app.state.engine.dispose()


def test_defaults_need_no_servers(tmp_path) -> None:
    settings = Settings.from_env({}, data_dir=tmp_path)
    assert settings.database_url.startswith("sqlite:///")
    from pirqa.storage import store_from_settings

    store = store_from_settings(settings)
    assert isinstance(store, LocalStore) and store.root == settings.objects_dir
    assert (tmp_path / "secret_key").exists()


def test_whole_flow_on_sqlite(embedded) -> None:
    settings, app, client = embedded
    url = settings.database_url
    _team_id, name = create_team(url, "embedded team")
    h = {"Authorization": f"Bearer {create_key(url, team=name, role='member')[1]}"}
    site = client.post("/v1/sites", headers=h, json={"name": "Chan Chan", "crs": "EPSG:32717"})
    assert site.status_code == 201
    st = client.post(f"/v1/sites/{site.json()['id']}/structures", headers=h,
                     json={"name": "tower", "footprint": FOOTPRINT})
    assert st.status_code == 201 and st.json()["expected_height_m"] == 1.5
    data = bytes(range(256)) * 9  # 2304 bytes: 3 parts of 1024
    up = client.post("/v1/uploads", headers=h, json={
        "filename": "tower.las", "size_bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest()}).json()
    assert up["part_count"] == 3
    for n in range(1, 4):
        assert client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h,
                          content=data[(n - 1) * 1024:n * 1024]).status_code == 200
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 200
    body = {"kind": "project", "structure_id": st.json()["id"], "upload_id": up["id"]}
    job = client.post("/v1/jobs", headers={**h, "Idempotency-Key": "k"}, json=body)
    assert job.status_code == 202
    same = client.post("/v1/jobs", headers={**h, "Idempotency-Key": "k"}, json=body)
    assert same.status_code == 200 and same.json()["id"] == job.json()["id"]
    job_id = job.json()["id"]
    # what the embedded worker does, through the same service functions
    engine = make_engine(url)
    store: LocalStore = app.state.store
    with make_sessionmaker(engine)() as s:
        assert jobs.start_attempt(s, job_id, task_id="embedded")
        key = artifact_key(job.json()["team_id"], job_id, "structure.mcop.npz")
        store.put_bytes(key, b"npz bytes")
        jobs.put_artifact(s, job_id=job_id, name="structure.mcop.npz", key=key,
                          content_type="application/x-npz", size_bytes=9)
        jobs.succeed(s, job_id)
    engine.dispose()
    got = client.get(f"/v1/jobs/{job_id}", headers=h).json()
    assert (got["state"], got["progress"]) == ("succeeded", 1.0)
    arts = client.get(f"/v1/jobs/{job_id}/artifacts", headers=h).json()["items"]
    assert [(a["name"], a["size_bytes"]) for a in arts] == [("structure.mcop.npz", 9)]
    assert client.get(arts[0]["url"]).content == b"npz bytes"
    # the embedded broker got the job's message (a file under data_dir/broker)
    broker = settings.data_dir / "broker"
    assert broker.is_dir() and any(p.is_file() for p in broker.rglob("*"))
    assert client.get("/healthz").json()["status"] == "ok"


def test_errors_are_json_on_sqlite(embedded) -> None:
    settings, _app, client = embedded
    _id, name = create_team(settings.database_url, "t")
    token = create_key(settings.database_url, team=name, role="viewer")[1]
    h = {"Authorization": f"Bearer {token}"}
    r = client.post("/v1/sites", headers=h, json={"name": "x", "crs": "EPSG:4326"})
    assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
    r = client.get("/v1/jobs/nope", headers=h)
    assert r.status_code == 404 and r.json()["error"]["message"] == "job nope does not exist"


def test_cli_roles_match_the_database() -> None:
    from pirqa.commands import admin
    from pirqa.db import ROLES

    assert admin.ROLES == ROLES


def test_admin_lists_and_revokes_keys(embedded, monkeypatch, capsys) -> None:
    from pirqa.cli import main

    settings, _app, client = embedded
    monkeypatch.setenv("PIRQA_DATABASE_URL", settings.database_url)
    from pirqa.config import get_settings

    get_settings.cache_clear()
    try:
        create_team(settings.database_url, "keyed")
        key_id, token = create_key(settings.database_url, team="keyed", role="member")
        headers = {"Authorization": f"Bearer {token}"}
        assert client.get("/v1/me", headers=headers).status_code == 200
        assert main(["admin", "list-keys", "--team", "keyed"]) == 0
        listed = capsys.readouterr().out
        assert key_id in listed and "active" in listed and token not in listed
        prefix = token[:11]
        assert main(["admin", "revoke-key", "--team", "keyed", prefix]) == 0
        assert f"revoked {prefix}" in capsys.readouterr().out
        assert client.get("/v1/me", headers=headers).status_code == 401
        assert main(["admin", "list-keys", "--team", "keyed"]) == 0
        assert "revoked" in capsys.readouterr().out
        assert main(["admin", "revoke-key", "--team", "keyed", "pq_nothing"]) == 2
        assert "has no key with id or prefix" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()
