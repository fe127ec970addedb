"""The local-folder object store (the S3 backend runs the same checks in the integration suite)."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

import pytest

from pirqa.errors import PirqaInputError
from pirqa.storage import (
    BLOB_ROUTE,
    LocalStore,
    ObjectNotFoundError,
    artifact_key,
    check_key,
    resolve_secret_key,
    safe_filename,
    upload_key,
)


@pytest.fixture
def store(tmp_path: Path) -> LocalStore:
    return LocalStore(tmp_path / "objects", secret_key="s3cret")


def test_put_get_stat_list_delete(store: LocalStore, tmp_path: Path) -> None:
    data = bytes(range(256)) * 5000  # > one chunk
    info = store.put_bytes("teams/a/x.bin", data, content_type="application/x-test")
    assert (info.size, info.content_type) == (len(data), "application/x-test")
    assert info.etag == hashlib.md5(data).hexdigest()
    src = tmp_path / "cloud.ply"
    src.write_bytes(b"ply\n")
    store.put_file("teams/a/sub/cloud.ply", src)
    assert store.get_bytes("teams/a/x.bin") == data
    store.get_file("teams/a/x.bin", tmp_path / "out" / "x.bin")
    assert (tmp_path / "out" / "x.bin").read_bytes() == data
    assert store.sha256("teams/a/x.bin") == hashlib.sha256(data).hexdigest()
    with store.open_stream("teams/a/x.bin") as f:
        assert f.read(3) == bytes([0, 1, 2])
    assert [i.key for i in store.list("teams/a/")] == ["teams/a/sub/cloud.ply", "teams/a/x.bin"]
    assert store.list("teams/b/") == []
    assert store.delete_prefix("teams/a/sub/") == 1
    store.delete("teams/a/x.bin")
    store.delete("teams/a/x.bin")  # missing is fine
    assert not store.exists("teams/a/x.bin")
    with pytest.raises(ObjectNotFoundError):
        store.stat("teams/a/x.bin")
    with pytest.raises(ObjectNotFoundError):
        store.get_bytes("teams/a/nothing")
    with pytest.raises(PirqaInputError, match="give a prefix"):
        store.delete_prefix("")


def test_short_stream_is_refused_and_leaves_nothing(store: LocalStore) -> None:
    with pytest.raises(PirqaInputError, match="expected 10 bytes"):
        store.put_stream("k/short", io.BytesIO(b"abc"), 10)
    assert not store.exists("k/short")
    assert list((store.root / "tmp").iterdir()) == []


@pytest.mark.parametrize("key", ["", "/abs", "a/../b", "a//b", "a\\b", "./a"])
def test_bad_keys_are_refused(store: LocalStore, key: str) -> None:
    with pytest.raises(PirqaInputError):
        check_key(key)
    with pytest.raises(PirqaInputError):
        store.put_bytes(key, b"x")


def test_server_made_keys() -> None:
    assert safe_filename("../../etc/passwd") == "passwd"
    assert safe_filename("C:\\scans\\Wall 3 (east).laz") == "Wall_3_east_.laz"
    assert safe_filename("...") == "file"
    assert upload_key("t", "u", "../x y.ply") == "teams/t/uploads/u/x_y.ply"
    assert artifact_key("t", "j", "mcop.npz") == "teams/t/jobs/j/mcop.npz"


def test_multipart_retry_replaces_a_part(store: LocalStore) -> None:
    key = "teams/a/uploads/u/c.ply"
    uid = store.create_multipart(key, content_type="text/plain")
    store.upload_part(key, uid, 2, io.BytesIO(b"world"), 5)
    store.upload_part(key, uid, 1, io.BytesIO(b"XXXXXX"), 6)
    store.upload_part(key, uid, 1, io.BytesIO(b"hello "), 6)  # the retry wins
    assert [(p.n, p.size) for p in store.list_parts(key, uid)] == [(1, 6), (2, 5)]
    info = store.complete_multipart(key, uid)
    assert store.get_bytes(key) == b"hello world"
    assert info.content_type == "text/plain" and info.size == 11
    with pytest.raises(ObjectNotFoundError):
        store.list_parts(key, uid)
    store.abort_multipart(key, uid)  # gone already: fine


def test_multipart_abort_and_wrong_key(store: LocalStore) -> None:
    uid = store.create_multipart("k/a")
    with pytest.raises(ObjectNotFoundError):
        store.upload_part("k/b", uid, 1, io.BytesIO(b"x"), 1)
    with pytest.raises(PirqaInputError, match="between 1 and 10000"):
        store.upload_part("k/a", uid, 0, io.BytesIO(b"x"), 1)
    store.abort_multipart("k/a", uid)
    with pytest.raises(ObjectNotFoundError):
        store.upload_part("k/a", uid, 1, io.BytesIO(b"x"), 1)
    with pytest.raises(ObjectNotFoundError):
        store.list_parts("k/a", "../../etc")


def test_signed_urls_verify_and_expire(store: LocalStore) -> None:
    url = store.presign_get("teams/a/x y.bin", 60)
    parts = urlsplit(url)
    assert parts.path.startswith(BLOB_ROUTE)
    key = unquote(parts.path[len(BLOB_ROUTE):])
    q = {k: v[0] for k, v in parse_qs(parts.query).items()}
    expires = int(q["expires"])
    assert key == "teams/a/x y.bin"
    assert store.verify("GET", key, expires=expires, sig=q["sig"])
    assert not store.verify("PUT", key, expires=expires, sig=q["sig"])
    assert not store.verify("GET", "teams/a/other", expires=expires, sig=q["sig"])
    assert not store.verify("GET", key, expires=expires + 1, sig=q["sig"])
    assert not store.verify("GET", key, expires=expires, sig=q["sig"], now=expires + 1)
    other = LocalStore(store.root, secret_key="different")
    assert not other.verify("GET", key, expires=expires, sig=q["sig"])
    part = urlsplit(store.presign_upload_part("k/a", "u1", 3, 60, size=1000))
    pq = {k: v[0] for k, v in parse_qs(part.query).items()}
    assert pq["size"] == "1000"
    assert store.verify("PUT", "k/a", expires=int(pq["expires"]), sig=pq["sig"],
                        upload_id="u1", part=3, size=1000)
    assert not store.verify("PUT", "k/a", expires=int(pq["expires"]), sig=pq["sig"],
                            upload_id="u1", part=4, size=1000)
    # the signature binds the part's size: a bigger body cannot ride on it
    for size in (1001, 10**9, None):
        assert not store.verify("PUT", "k/a", expires=int(pq["expires"]), sig=pq["sig"],
                                upload_id="u1", part=3, size=size)


def test_secret_key_is_made_once(tmp_path: Path, embedded_settings) -> None:
    settings = embedded_settings.replace(secret_key="")
    first = resolve_secret_key(settings)
    assert len(first) == 64 and resolve_secret_key(settings) == first
    assert (settings.data_dir / "secret_key").stat().st_mode & 0o077 == 0
