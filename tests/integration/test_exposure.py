"""Secrets and exposure on the real services: the API's log holds no key and no URL signature;
presigned URLs expire in minutes and open one object; the bucket refuses anonymous access."""

from __future__ import annotations

import re
import time
import uuid
from urllib.parse import urlsplit, urlunsplit

import httpx
import pytest
from api_helpers import WALL_FOOTPRINT, sha256_hex
from fixtures_services import create_database, drop_database, run_env, start_api

from pirqa.storage import S3Store

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def s3_store(seaweed):
    return S3Store(endpoint=seaweed.endpoint, access_key=seaweed.access_key,
                   secret_key=seaweed.secret_key, bucket="pirqa-exposure", secure=False)


def test_the_api_log_holds_no_key_and_no_signature(tmp_path, seaweed) -> None:
    """Run ``pirqa serve`` (uvicorn, access log on), use keys and presigned URLs, grep its log."""
    from pirqa.commands.admin import create_key, create_team
    from pirqa.db import init_db

    url = create_database("pirqa_log")
    try:
        init_db(url)
        env = run_env(tmp_path, seaweed, url, "")
        for name in ("PIRQA_S3_ENDPOINT", "PIRQA_BROKER_URL"):  # local store: blob URLs
            env.pop(name)
        env["PIRQA_DATA_DIR"] = str(tmp_path / "var")
        log = tmp_path / "api.log"
        proc, base = start_api(env, log)
        try:
            _, team = create_team(url, f"log-{uuid.uuid4().hex[:8]}")
            key = create_key(url, team=team, role="member")[1]
            secrets = _use_the_api(base, key)
        finally:
            proc.stop()
    finally:
        drop_database(url)
    text = log.read_text(errors="replace")
    assert "/v1/blobs/" in text and "/v1/uploads" in text  # the access log is on
    for secret in [key, key[11:], *secrets]:
        assert secret not in text, f"a secret reached the log: {secret[:12]}…"
    assert "sig=[redacted]" in text


def _use_the_api(base: str, key: str) -> list[str]:
    """Requests that put keys and signatures on the wire; return the signatures used."""
    h = {"Authorization": f"Bearer {key}"}
    with httpx.Client(base_url=base, timeout=10) as c:
        assert c.get("/v1/me", headers=h).status_code == 200
        assert c.get("/v1/me", headers={"Authorization": f"Bearer {key}x"}).status_code == 401
        data = b"ply\nformat ascii 1.0\n" * 4
        up = c.post("/v1/uploads", headers=h, json={"filename": "c.ply", "size_bytes": len(data),
                                                    "sha256": sha256_hex(data)}).json()
        part = c.post(f"/v1/uploads/{up['id']}/parts/1/url", headers=h).json()
        assert httpx.put(part["url"], content=data, timeout=10).status_code == 200
        assert c.post(f"/v1/uploads/{up['id']}/commit", headers=h).status_code == 200
        site = c.post("/v1/sites", headers=h, json={"name": "s", "crs": "EPSG:32719"}).json()
        c.post(f"/v1/sites/{site['id']}/structures", headers=h,
               json={"name": "w", "footprint": WALL_FOOTPRINT})
    return [re.search(r"sig=([0-9a-f]+)", part["url"]).group(1)]


def test_presigned_urls_expire_and_open_one_object(s3_store) -> None:
    a, b = f"teams/t-{uuid.uuid4().hex[:6]}/jobs/j/a.bin", "teams/other/jobs/j/b.bin"
    s3_store.put_bytes(a, b"object a")
    s3_store.put_bytes(b, b"object b")
    url = s3_store.presign_get(a, 3)
    assert httpx.get(url, timeout=10).content == b"object a"
    # the same signature on another object's path is refused
    parts = urlsplit(url)
    other = urlunsplit(parts._replace(path=parts.path.replace(a, b)))
    r = httpx.get(other, timeout=10)
    assert r.status_code == 403 and b"object b" not in r.content
    # so is a changed expiry, and the URL itself once expired
    longer = url.replace("X-Amz-Expires=3", "X-Amz-Expires=3600")
    assert httpx.get(longer, timeout=10).status_code == 403
    time.sleep(4.5)
    assert httpx.get(url, timeout=10).status_code == 403


def test_a_presigned_part_url_accepts_that_part_only(s3_store) -> None:
    key = f"teams/t-{uuid.uuid4().hex[:6]}/uploads/u/c.ply"
    upload_id = s3_store.create_multipart(key)
    try:
        url = s3_store.presign_upload_part(key, upload_id, 1, 60, size=10)
        elsewhere = url.replace("partNumber=1", "partNumber=2")
        assert httpx.put(elsewhere, content=b"x" * 10, timeout=10).status_code == 403
        other_key = url.replace("/uploads/u/c.ply", "/uploads/u/d.ply")
        assert httpx.put(other_key, content=b"x" * 10, timeout=10).status_code == 403
        assert httpx.put(url, content=b"x" * 10, timeout=10).status_code == 200
        assert [p.n for p in s3_store.list_parts(key, upload_id)] == [1]
    finally:
        s3_store.abort_multipart(key, upload_id)


def test_the_bucket_refuses_anonymous_access(seaweed, s3_store) -> None:
    key = f"teams/t-{uuid.uuid4().hex[:6]}/uploads/u/c.ply"
    s3_store.put_bytes(key, b"private")
    base = f"http://{seaweed.endpoint}/{s3_store.bucket}"
    for method, path in [("GET", f"/{key}"), ("GET", "/"), ("GET", "/?list-type=2"),
                         ("PUT", "/teams/anon/x"), ("DELETE", f"/{key}")]:
        r = httpx.request(method, base + path, content=b"x" if method == "PUT" else None,
                          timeout=10)
        assert r.status_code in (401, 403), (method, path, r.status_code)
        assert b"private" not in r.content
    assert s3_store.get_bytes(key) == b"private"
    assert not s3_store.exists("teams/anon/x")
