"""Resumable uploads over HTTP: parts, retries, commit checks, presigned parts, S3 backend."""

from __future__ import annotations

import random
from urllib.parse import urlsplit

import pytest
from api_helpers import TEST_MAX_UPLOAD, TEST_PART_SIZE, make_app, sha256_hex, upload_bytes
from fastapi.testclient import TestClient
from fixtures_services import seaweed  # noqa: F401 - fixture

pytestmark = pytest.mark.integration


def _data(size: int, seed: int = 1) -> bytes:
    return random.Random(seed).randbytes(size)


def _create(client, h, data: bytes, *, sha: str | None = None, size: int | None = None):
    r = client.post("/v1/uploads", headers=h, json={
        "filename": "scan.ply", "size_bytes": len(data) if size is None else size,
        "sha256": sha or sha256_hex(data)})
    return r


def test_upload_in_parts_and_commit(client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(2 * TEST_PART_SIZE + 100)
    r = _create(client, h, data)
    assert r.status_code == 201
    up = r.json()
    assert (up["part_size"], up["part_count"], up["state"]) == (TEST_PART_SIZE, 3, "created")
    # parts in any order
    for n in (3, 1, 2):
        chunk = data[(n - 1) * TEST_PART_SIZE:n * TEST_PART_SIZE]
        p = client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h, content=chunk)
        assert p.status_code == 200
        assert p.json()["size_bytes"] == len(chunk) and p.json()["sha256"] == sha256_hex(chunk)
    assert client.get(f"/v1/uploads/{up['id']}", headers=h).json()["parts_received"] == [1, 2, 3]
    c = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
    assert c.status_code == 200 and c.json()["state"] == "committed"
    assert c.json()["committed_at"] is not None
    # the object is under the team's prefix, named by the server
    objects = local_store.list(f"teams/{team.id}/uploads/{up['id']}/")
    assert [o.key.rsplit("/", 1)[-1] for o in objects] == ["scan.ply"]
    assert local_store.get_bytes(objects[0].key) == data
    # committing again answers the same; parts can no longer change
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).json() == c.json()
    again = client.put(f"/v1/uploads/{up['id']}/parts/1", headers=h,
                       content=data[:TEST_PART_SIZE])
    assert again.status_code == 409 and "committed already" in again.json()["error"]["message"]


def test_part_retry_overwrites(client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(TEST_PART_SIZE + 10, seed=2)
    up = _create(client, h, data).json()
    wrong = bytes(TEST_PART_SIZE)
    assert client.put(f"/v1/uploads/{up['id']}/parts/1", headers=h,
                      content=wrong).status_code == 200
    assert client.put(f"/v1/uploads/{up['id']}/parts/1", headers=h,
                      content=data[:TEST_PART_SIZE]).status_code == 200
    assert client.put(f"/v1/uploads/{up['id']}/parts/2", headers=h,
                      content=data[TEST_PART_SIZE:]).status_code == 200
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 200
    key = local_store.list(f"teams/{team.id}/uploads/{up['id']}/")[0].key
    assert local_store.get_bytes(key) == data


def test_wrong_checksum_is_refused_and_upload_stays_open(client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(TEST_PART_SIZE + 5, seed=3)
    up = _create(client, h, data).json()
    bad = bytearray(data)
    bad[7] ^= 0xFF
    for n in (1, 2):
        client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h,
                   content=bytes(bad[(n - 1) * TEST_PART_SIZE:n * TEST_PART_SIZE]))
    r = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "checksum_mismatch"
    assert sha256_hex(bytes(bad)) in err["message"] and up["sha256"] in err["message"]
    assert "upload every part again" in err["message"]
    state = client.get(f"/v1/uploads/{up['id']}", headers=h).json()
    assert (state["state"], state["parts_received"]) == ("created", [])
    assert local_store.list(f"teams/{team.id}/uploads/{up['id']}/") == []
    # a job cannot use it
    site = client.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:4326"}).json()
    from api_helpers import WALL_FOOTPRINT

    st = client.post(f"/v1/sites/{site['id']}/structures", headers=h,
                     json={"name": "w", "footprint": WALL_FOOTPRINT}).json()
    j = client.post("/v1/jobs", headers=h, json={"kind": "project", "structure_id": st["id"],
                                                 "upload_id": up["id"]})
    assert j.status_code == 409 and "not committed" in j.json()["error"]["message"]
    # sending the right bytes afterwards works
    for n in (1, 2):
        client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h,
                   content=data[(n - 1) * TEST_PART_SIZE:n * TEST_PART_SIZE])
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).json()["state"] == "committed"


def test_missing_part_is_refused(client, make_team) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(3 * TEST_PART_SIZE, seed=4)
    up = _create(client, h, data).json()
    client.put(f"/v1/uploads/{up['id']}/parts/1", headers=h, content=data[:TEST_PART_SIZE])
    r = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
    assert r.status_code == 409
    assert r.json()["error"]["message"].startswith("parts 2, 3 of 3 have not been uploaded")
    assert client.get(f"/v1/uploads/{up['id']}", headers=h).json()["state"] == "created"


def test_oversize_upload_is_413(client, make_team) -> None:
    team = make_team(roles=("member",))
    r = client.post("/v1/uploads", headers=team.auth(), json={
        "filename": "huge.laz", "size_bytes": TEST_MAX_UPLOAD + 1, "sha256": "0" * 64})
    assert r.status_code == 413
    assert r.json()["error"]["code"] == "too_large"
    assert str(TEST_MAX_UPLOAD) in r.json()["error"]["message"]
    assert client.get("/v1/uploads", headers=team.auth()).json() == {"items": [], "total": 0,
                                                                      "next": None}


@pytest.mark.parametrize(("n", "size", "words"), [
    (1, TEST_PART_SIZE - 1, f"must have exactly {TEST_PART_SIZE} bytes"),
    (1, TEST_PART_SIZE + 1, f"must have exactly {TEST_PART_SIZE} bytes"),
    (2, 11, "must have exactly 10 bytes"),
    (3, 10, "out of range"),
])
def test_wrong_part_sizes_are_refused(client, make_team, n, size, words) -> None:
    team = make_team(roles=("member",))
    up = _create(client, team.auth(), _data(TEST_PART_SIZE + 10)).json()
    r = client.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=team.auth(),
                   content=bytes(size))
    assert r.status_code == 422 and words in r.json()["error"]["message"]


def test_chunked_part_longer_than_declared_is_refused(client, make_team) -> None:
    team = make_team(roles=("member",))
    up = _create(client, team.auth(), _data(TEST_PART_SIZE + 10)).json()

    def body():
        for _ in range(4):
            yield bytes(TEST_PART_SIZE // 2)

    r = client.put(f"/v1/uploads/{up['id']}/parts/1", headers=team.auth(), content=body())
    assert r.status_code == 422 and "more were sent" in r.json()["error"]["message"]
    assert client.get(f"/v1/uploads/{up['id']}", headers=team.auth()).json()[
        "parts_received"] == []


@pytest.mark.parametrize("body", [
    {"filename": "a.ply", "size_bytes": 0, "sha256": "0" * 64},
    {"filename": "a.ply", "size_bytes": 10, "sha256": "xyz"},
    {"filename": "", "size_bytes": 10, "sha256": "0" * 64},
    {"filename": "a.ply", "size_bytes": 10},
])
def test_bad_upload_requests_are_422(client, make_team, body) -> None:
    team = make_team(roles=("member",))
    r = client.post("/v1/uploads", headers=team.auth(), json=body)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid"


def test_client_filename_cannot_escape_the_team_prefix(client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    data = b"x" * 10
    r = client.post("/v1/uploads", headers=team.auth(), json={
        "filename": "../../../other-team/evil.ply", "size_bytes": 10, "sha256": sha256_hex(data)})
    up = r.json()
    client.put(f"/v1/uploads/{up['id']}/parts/1", headers=team.auth(), content=data)
    client.post(f"/v1/uploads/{up['id']}/commit", headers=team.auth())
    keys = [o.key for o in local_store.list(f"teams/{team.id}/")]
    assert keys == [f"teams/{team.id}/uploads/{up['id']}/evil.ply"]


def test_presigned_parts_through_the_local_store(client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(TEST_PART_SIZE + 33, seed=5)
    up = _create(client, h, data).json()
    for n in (1, 2):
        r = client.post(f"/v1/uploads/{up['id']}/parts/{n}/url", headers=h)
        assert r.status_code == 200
        signed = r.json()
        assert signed["method"] == "PUT" and signed["size_bytes"] == len(
            data[(n - 1) * TEST_PART_SIZE:n * TEST_PART_SIZE])
        url = urlsplit(signed["url"])
        assert url.scheme == "http" and "sig=" in url.query
        # no API key needed: the signature is the permission
        put = client.put(f"{url.path}?{url.query}",
                         content=data[(n - 1) * TEST_PART_SIZE:n * TEST_PART_SIZE])
        assert put.status_code == 200, put.text
        # the signature binds the part number
        other = url.query.replace(f"part={n}", f"part={3 - n}")
        assert client.put(f"{url.path}?{other}", content=b"x").status_code == 403
    c = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
    assert c.status_code == 200, c.text
    key = local_store.list(f"teams/{team.id}/uploads/{up['id']}/")[0].key
    assert local_store.get_bytes(key) == data


def test_delete_upload(client, make_team, local_store) -> None:
    team = make_team(roles=("member",))
    up = upload_bytes(client, team.auth(), b"0123456789")
    assert client.delete(f"/v1/uploads/{up['id']}", headers=team.auth()).status_code == 204
    assert client.get(f"/v1/uploads/{up['id']}", headers=team.auth()).json()["state"] == "aborted"
    assert local_store.list(f"teams/{team.id}/uploads/") == []


# ------------------------------------------------------------------ the S3 backend (SeaweedFS)


@pytest.fixture(scope="module")
def s3_client(seaweed, api_settings, pg_engine):  # noqa: F811 - fixture
    from pirqa.storage import S3Store

    store = S3Store(endpoint=seaweed.endpoint, access_key=seaweed.access_key,
                    secret_key=seaweed.secret_key, bucket="pirqa-api-uploads")
    app = make_app(api_settings.replace(max_upload_bytes=50 * 1024 * 1024), store, pg_engine)
    with TestClient(app) as c:
        yield c, store


def test_s3_upload_retry_presign_and_checksum(s3_client, make_team) -> None:
    client, store = s3_client
    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(store.min_part_size + 1000, seed=6)
    up = _create(client, h, data).json()
    assert up["part_size"] == store.min_part_size and up["part_count"] == 2
    size = up["part_size"]
    # part 1 sent wrong, then again (the retry must win), part 2 through a presigned URL
    assert client.put(f"/v1/uploads/{up['id']}/parts/1", headers=h,
                      content=bytes(size)).status_code == 200
    assert client.put(f"/v1/uploads/{up['id']}/parts/1", headers=h,
                      content=data[:size]).status_code == 200
    signed = client.post(f"/v1/uploads/{up['id']}/parts/2/url", headers=h).json()
    import httpx

    assert httpx.put(signed["url"], content=data[size:]).status_code == 200
    c = client.post(f"/v1/uploads/{up['id']}/commit", headers=h)
    assert c.status_code == 200, c.text
    key = f"teams/{team.id}/uploads/{up['id']}/scan.ply"
    assert store.stat(key).size == len(data) and store.sha256(key) == sha256_hex(data)
    # a wrong checksum on S3: refused, parts discarded, upload still open
    up2 = _create(client, h, data, sha="ab" * 32).json()
    client.put(f"/v1/uploads/{up2['id']}/parts/1", headers=h, content=data[:size])
    client.put(f"/v1/uploads/{up2['id']}/parts/2", headers=h, content=data[size:])
    r = client.post(f"/v1/uploads/{up2['id']}/commit", headers=h)
    assert r.status_code == 422 and r.json()["error"]["code"] == "checksum_mismatch"
    assert client.get(f"/v1/uploads/{up2['id']}", headers=h).json()["state"] == "created"
    assert not store.exists(f"teams/{team.id}/uploads/{up2['id']}/scan.ply")


def test_same_part_sent_concurrently(client, make_team, local_store) -> None:
    from concurrent.futures import ThreadPoolExecutor

    team = make_team(roles=("member",))
    h = team.auth()
    data = _data(TEST_PART_SIZE + 3, seed=9)
    up = _create(client, h, data).json()
    with ThreadPoolExecutor(4) as pool:
        codes = list(pool.map(lambda _: client.put(
            f"/v1/uploads/{up['id']}/parts/1", headers=h,
            content=data[:TEST_PART_SIZE]).status_code, range(8)))
    assert codes == [200] * 8
    client.put(f"/v1/uploads/{up['id']}/parts/2", headers=h, content=data[TEST_PART_SIZE:])
    assert client.get(f"/v1/uploads/{up['id']}", headers=h).json()["parts_received"] == [1, 2]
    assert client.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 200
