"""Helpers of the API integration tests (the fixtures are in conftest.py)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import Engine

from pirqa.config import Settings
from pirqa.storage import ObjectStore

# small parts so that multi-part uploads stay tiny in tests
TEST_PART_SIZE = 1024
TEST_MAX_UPLOAD = 200_000


@dataclass
class TeamKeys:
    """A team made through the admin CLI functions, with one key per role."""

    id: str
    name: str
    keys: dict[str, str] = field(default_factory=dict)

    def auth(self, role: str = "member") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[role]}"}


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


WALL_FOOTPRINT = {"type": "FeatureCollection", "features": [{
    "type": "Feature", "properties": {},
    "geometry": {"type": "LineString", "coordinates": [[0.0, 0.0], [4.0, 0.0]]}}]}


def upload_bytes(client: TestClient, headers: dict[str, str], data: bytes,
                 filename: str = "cloud.ply") -> dict:
    """Create an upload, send its parts and commit it; return the committed upload."""
    r = client.post("/v1/uploads", headers=headers,
                    json={"filename": filename, "size_bytes": len(data),
                          "sha256": sha256_hex(data)})
    assert r.status_code == 201, r.text
    up = r.json()
    size = up["part_size"]
    for n in range(1, up["part_count"] + 1):
        r = client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=headers,
                       content=data[(n - 1) * size:n * size])
        assert r.status_code == 200, r.text
    r = client.post(f"/v1/uploads/{up['id']}/commit", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()


def make_app(settings: Settings, store: ObjectStore, engine: Engine) -> FastAPI:
    from services.api.main import create_app

    return create_app(settings, store=store, engine=engine)
