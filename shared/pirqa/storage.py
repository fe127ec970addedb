"""The object store: one interface, an S3 backend (MinIO SDK) and a local-folder backend.

Large things (clouds, MCOP files, checkpoints, outputs) live here; the database and the broker
only carry their keys. Keys are built by the server (:func:`upload_key`, :func:`artifact_key`)
under the owning team's prefix, never from client paths.

Nothing here reads a whole object into memory: transfers go in chunks of at most
:data:`CHUNK` bytes, except that :class:`S3Store` holds one multipart *part* at a time (the MinIO
SDK sends a part from memory), which the upload's part size bounds.

Presigned URLs: the S3 backend signs with the S3 server's own scheme. The local backend signs
with an HMAC over (method, key, expiry[, upload id, part]) and returns a path on the API,
``/v1/blobs/<key>?...``, that the API serves after :meth:`LocalStore.verify` checks it.
"""

from __future__ import annotations

import builtins
import contextlib
import hashlib
import hmac
import io
import json
import mimetypes
import os
import re
import shutil
import tempfile
import time
import unicodedata
import uuid
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import IO, Any, BinaryIO, cast
from urllib.parse import quote, urlencode

from pirqa import faults
from pirqa.errors import PirqaError, PirqaInputError

CHUNK = 1024 * 1024
DEFAULT_TYPE = "application/octet-stream"
BLOB_ROUTE = "/v1/blobs/"


class ObjectNotFoundError(PirqaError, FileNotFoundError):
    """No object under that key (or no multipart upload with that id)."""


@dataclass(frozen=True)
class ObjectInfo:
    key: str
    size: int
    etag: str
    content_type: str = DEFAULT_TYPE
    last_modified: datetime | None = None


@dataclass(frozen=True)
class MultipartInfo:
    """A multipart upload in progress (started, neither completed nor aborted)."""

    key: str
    upload_id: str
    initiated: datetime | None = None


@dataclass(frozen=True)
class PartInfo:
    n: int
    etag: str
    size: int


# ---------------------------------------------------------------------------------------- keys

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_filename(name: str, *, default: str = "file") -> str:
    """Reduce a client-given file name to ``[A-Za-z0-9._-]``, without folders or leading dots."""
    base = re.split(r"[\\/]", name or "")[-1]
    base = unicodedata.normalize("NFKD", base).encode("ascii", "ignore").decode()
    base = _SAFE.sub("_", base).strip("._-")[:200]
    return base or default


def upload_key(team_id: str, upload_id: str, filename: str) -> str:
    """Key of an uploaded file."""
    return f"teams/{team_id}/uploads/{upload_id}/{safe_filename(filename)}"


def preview_key(upload_key_: str) -> str:
    """Key of an upload's top-down preview: under the upload's own prefix, beside the file."""
    return upload_key_.rsplit("/", 1)[0] + "/preview/topdown.png"


def artifact_key(team_id: str, job_id: str, name: str) -> str:
    """Key of a job's artifact (re-runs of the job write the same key)."""
    return f"teams/{team_id}/jobs/{job_id}/{safe_filename(name)}"


def team_prefix(team_id: str) -> str:
    return f"teams/{team_id}/"


def check_key(key: str) -> str:
    """Return ``key`` if it is a clean relative object key, else raise PirqaInputError."""
    parts = key.split("/")
    if (not key or key.startswith("/") or "\\" in key or "\x00" in key
            or any(p in ("", ".", "..") for p in parts)):
        raise PirqaInputError(f"{key!r} is not a valid object key", source="key")
    return key


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def _copy(src: IO[bytes], dst: IO[bytes], length: int | None, *hashes: Any) -> int:
    """Copy ``length`` bytes (or all) from src to dst in chunks, updating ``hashes``."""
    done = 0
    while length is None or done < length:
        want = CHUNK if length is None else min(CHUNK, length - done)
        chunk = src.read(want)
        if not chunk:
            break
        dst.write(chunk)
        for h in hashes:
            h.update(chunk)
        done += len(chunk)
    if length is not None and done != length:
        raise PirqaInputError(f"expected {length} bytes but the stream ended after {done}",
                              source="stream")
    return done


# ----------------------------------------------------------------------------------- interface


class ObjectStore(ABC):
    """Where large objects live. Keys are relative paths like ``teams/<id>/jobs/<id>/x.npz``."""

    #: the smallest size of a multipart part other than the last one
    min_part_size: int = 1

    @abstractmethod
    def put_stream(self, key: str, stream: IO[bytes], length: int, *,
                   content_type: str = DEFAULT_TYPE) -> ObjectInfo:
        """Store ``length`` bytes read from ``stream`` under ``key``."""

    def put_file(self, key: str, path: str | os.PathLike[str], *,
                 content_type: str | None = None) -> ObjectInfo:
        """Store a local file under ``key``."""
        ctype = content_type or mimetypes.guess_type(str(path))[0] or DEFAULT_TYPE
        with open(path, "rb") as f:
            return self.put_stream(key, f, os.fstat(f.fileno()).st_size, content_type=ctype)

    def put_bytes(self, key: str, data: bytes, *, content_type: str = DEFAULT_TYPE) -> ObjectInfo:
        """Store a small object from memory."""
        return self.put_stream(key, io.BytesIO(data), len(data), content_type=content_type)

    @abstractmethod
    def open_stream(self, key: str) -> contextlib.AbstractContextManager[IO[bytes]]:
        """Open the object for reading: ``with store.open_stream(key) as f: f.read(n)``."""

    def get_file(self, key: str, path: str | os.PathLike[str]) -> ObjectInfo:
        """Download the object to ``path`` (written atomically)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".part-")
        try:
            with os.fdopen(fd, "wb") as out, self.open_stream(key) as src:
                _copy(src, out, None)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        return self.stat(key)

    def get_bytes(self, key: str) -> bytes:
        """Read a small object into memory."""
        with self.open_stream(key) as f:
            return f.read()

    def get_range(self, key: str, offset: int, length: int) -> bytes:
        """Read ``length`` bytes from ``offset`` (fewer at the object's end): one range
        request on S3. This default streams past ``offset``; the stores override it."""
        with self.open_stream(key) as f:
            while offset > 0:
                skipped = len(f.read(min(offset, CHUNK)))
                if not skipped:
                    return b""
                offset -= skipped
            return f.read(length)

    def sha256(self, key: str) -> str:
        """Hex sha256 of the stored object, streamed."""
        h = hashlib.sha256()
        with self.open_stream(key) as f:
            for chunk in iter(lambda: f.read(CHUNK), b""):
                h.update(chunk)
        return h.hexdigest()

    @abstractmethod
    def stat(self, key: str) -> ObjectInfo:
        """Size, etag and content type; raises :class:`ObjectNotFoundError`."""

    def exists(self, key: str) -> bool:
        try:
            self.stat(key)
        except ObjectNotFoundError:
            return False
        return True

    @abstractmethod
    def delete(self, key: str) -> None:
        """Delete the object; deleting a missing object is not an error."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[ObjectInfo]:
        """Every object whose key starts with ``prefix``, sorted by key."""

    def delete_prefix(self, prefix: str) -> int:
        """Delete every object under ``prefix``; return how many."""
        if not prefix:
            raise PirqaInputError("refusing to delete every object: give a prefix",
                                  source="prefix")
        infos = self.list(prefix)
        for info in infos:
            self.delete(info.key)
        return len(infos)

    # multipart
    @abstractmethod
    def create_multipart(self, key: str, *, content_type: str = DEFAULT_TYPE) -> str:
        """Start a multipart upload to ``key``; return its upload id."""

    @abstractmethod
    def upload_part(self, key: str, upload_id: str, n: int, stream: IO[bytes],
                    length: int) -> PartInfo:
        """Store part ``n`` (from 1); sending a part again replaces it."""

    @abstractmethod
    def list_parts(self, key: str, upload_id: str) -> builtins.list[PartInfo]:
        """The parts received so far, by number."""

    @abstractmethod
    def complete_multipart(self, key: str, upload_id: str,
                           parts: Iterable[PartInfo] | None = None) -> ObjectInfo:
        """Join the parts (all received ones by default) into the object."""

    @abstractmethod
    def abort_multipart(self, key: str, upload_id: str) -> None:
        """Drop the multipart upload and its parts; aborting twice is not an error."""

    @abstractmethod
    def list_multipart(self, prefix: str = "") -> builtins.list[MultipartInfo]:
        """Multipart uploads in progress whose key starts with ``prefix`` (for retention)."""

    # presigned URLs
    @abstractmethod
    def presign_get(self, key: str, ttl_s: int, *, filename: str | None = None) -> str:
        """A URL that downloads the object for ``ttl_s`` seconds."""

    @abstractmethod
    def presign_put(self, key: str, ttl_s: int, *, size: int) -> str:
        """A URL that accepts one PUT of exactly ``size`` bytes to ``key`` for ``ttl_s`` s."""

    @abstractmethod
    def presign_upload_part(self, key: str, upload_id: str, n: int, ttl_s: int, *,
                            size: int) -> str:
        """A URL that accepts a PUT of part ``n`` of exactly ``size`` bytes.

        The size is part of the signature: a URL handed out for a 1-byte part cannot store
        more (the quota counts the declared size)."""

    @abstractmethod
    def check(self) -> None:
        """Raise if the store cannot be reached (for health checks)."""


# ------------------------------------------------------------------------------- local folder


class LocalStore(ObjectStore):
    """Objects as files under ``root`` (the embedded default).

    Layout: ``data/<key>`` the objects, ``meta/<key>.json`` their content types,
    ``multipart/<upload id>/<n>`` parts in flight, ``tmp/`` files being written.
    Writes go to ``tmp/`` first and are renamed into place, so readers never see half an object.
    """

    def __init__(self, root: str | os.PathLike[str], *, secret_key: str | bytes,
                 base_url: str = "") -> None:
        self.root = Path(root).resolve()
        self._secret = secret_key.encode() if isinstance(secret_key, str) else secret_key
        if not self._secret:
            raise PirqaInputError("the local store needs a secret key to sign URLs",
                                  source="secret_key")
        self.base_url = base_url.rstrip("/")
        for sub in ("data", "meta", "multipart", "tmp"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / "data" / check_key(key)

    def _meta(self, key: str) -> Path:
        return self.root / "meta" / (check_key(key) + ".json")

    def _mp_dir(self, upload_id: str) -> Path:
        if not re.fullmatch(r"[0-9a-f]{32}", upload_id or ""):
            raise ObjectNotFoundError(f"no multipart upload {upload_id!r}")
        return self.root / "multipart" / upload_id

    def sweep_tmp(self, *, older_than_s: float = 3600.0,
                  now: float | None = None) -> list[str]:
        """Remove what writers killed mid-way left in ``tmp/``; return the names removed.

        The folder of an ended multipart upload (``done-*``: the rename that ended the upload
        came first, so nothing reads it again) goes at any age; a half-written object only
        once it is older than ``older_than_s`` (a live writer's file is younger)."""
        now = time.time() if now is None else now
        removed = []
        with contextlib.suppress(FileNotFoundError):
            for entry in os.scandir(self.root / "tmp"):
                try:
                    old = now - entry.stat(follow_symlinks=False).st_mtime > older_than_s
                except FileNotFoundError:
                    continue
                if entry.name.startswith("done-") and entry.is_dir(follow_symlinks=False):
                    shutil.rmtree(entry.path, ignore_errors=True)
                elif old and entry.is_file(follow_symlinks=False):
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(entry.path)
                else:
                    continue
                removed.append(entry.name)
        return sorted(removed)

    def _write(self, dest: Path, stream: IO[bytes], length: int | None) -> tuple[int, str]:
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.root / "tmp")
        md5 = hashlib.md5(usedforsecurity=False)
        try:
            with os.fdopen(fd, "wb") as out:
                size = _copy(stream, out, length, md5)
            os.replace(tmp, dest)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        return size, md5.hexdigest()

    def put_stream(self, key: str, stream: IO[bytes], length: int, *,
                   content_type: str = DEFAULT_TYPE) -> ObjectInfo:
        size, etag = self._write(self._path(key), stream, length)
        self._write_meta(key, content_type, etag)
        return self.stat(key)

    def _write_meta(self, key: str, content_type: str, etag: str) -> None:
        meta = json.dumps({"content_type": content_type, "etag": etag}).encode()
        self._write(self._meta(key), io.BytesIO(meta), len(meta))

    @contextlib.contextmanager
    def open_stream(self, key: str) -> Iterator[IO[bytes]]:
        try:
            f = open(self._path(key), "rb")  # closed by the with below
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise ObjectNotFoundError(f"no object {key!r}") from None
        with f:
            yield f

    def get_range(self, key: str, offset: int, length: int) -> bytes:
        try:
            with open(self._path(key), "rb") as f:
                f.seek(offset)
                return f.read(length)
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise ObjectNotFoundError(f"no object {key!r}") from None

    def stat(self, key: str) -> ObjectInfo:
        path = self._path(key)
        try:
            st = path.stat()
        except (FileNotFoundError, NotADirectoryError):
            raise ObjectNotFoundError(f"no object {key!r}") from None
        if not path.is_file():
            raise ObjectNotFoundError(f"no object {key!r}")
        try:
            meta = json.loads(self._meta(key).read_text())
        except (FileNotFoundError, ValueError):
            meta = {}
        return ObjectInfo(key=key, size=st.st_size, etag=meta.get("etag", ""),
                          content_type=meta.get("content_type") or DEFAULT_TYPE,
                          last_modified=datetime.fromtimestamp(st.st_mtime, UTC))

    def delete(self, key: str) -> None:
        for p in (self._path(key), self._meta(key)):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        data = self.root / "data"
        out = []
        for dirpath, _dirs, files in os.walk(data):
            for name in files:
                key = Path(dirpath, name).relative_to(data).as_posix()
                if key.startswith(prefix):
                    out.append(self.stat(key))
        return sorted(out, key=lambda i: i.key)

    def create_multipart(self, key: str, *, content_type: str = DEFAULT_TYPE) -> str:
        upload_id = uuid.uuid4().hex
        d = self._mp_dir(upload_id)
        d.mkdir(parents=True)
        (d / "upload.json").write_text(json.dumps({"key": check_key(key),
                                                   "content_type": content_type}))
        return upload_id

    def _mp_info(self, key: str, upload_id: str) -> dict[str, str]:
        d = self._mp_dir(upload_id)
        try:
            info = json.loads((d / "upload.json").read_text())
        except FileNotFoundError:
            raise ObjectNotFoundError(f"no multipart upload {upload_id!r}") from None
        if info["key"] != key:
            raise ObjectNotFoundError(f"multipart upload {upload_id!r} is not for {key!r}")
        return info

    def upload_part(self, key: str, upload_id: str, n: int, stream: IO[bytes],
                    length: int) -> PartInfo:
        self._mp_info(key, upload_id)
        if not 1 <= n <= 10000:
            raise PirqaInputError(f"part number must be between 1 and 10000, got {n}",
                                  source="n")
        size, etag = self._write(self._mp_dir(upload_id) / f"{n:05d}", stream, length)
        return PartInfo(n=n, etag=etag, size=size)

    def list_parts(self, key: str, upload_id: str) -> builtins.list[PartInfo]:
        self._mp_info(key, upload_id)
        parts = []
        for p in sorted(self._mp_dir(upload_id).glob("[0-9]" * 5)):
            md5 = hashlib.md5(usedforsecurity=False)
            with open(p, "rb") as f:
                while chunk := f.read(CHUNK):
                    md5.update(chunk)
            parts.append(PartInfo(n=int(p.name), etag=md5.hexdigest(), size=p.stat().st_size))
        return parts

    def complete_multipart(self, key: str, upload_id: str,
                           parts: Iterable[PartInfo] | None = None) -> ObjectInfo:
        info = self._mp_info(key, upload_id)
        d = self._mp_dir(upload_id)
        numbers = ([p.n for p in parts] if parts is not None
                   else [int(p.name) for p in sorted(d.glob("[0-9]" * 5))])
        if not numbers:
            raise PirqaInputError("a multipart upload needs at least one part", source="parts")
        streams = _ConcatReader([d / f"{n:05d}" for n in numbers])
        with streams:
            _size, etag = self._write(self._path(key), cast(IO[bytes], streams), None)
        self._write_meta(key, info["content_type"], f"{etag}-{len(numbers)}")
        faults.step(faults.COMPLETE_JOINED)
        # one rename ends the multipart upload (as S3's complete does, all at once): a crash
        # before it leaves every part in place, after it none; the folder is removed later
        done = self.root / "tmp" / f"done-{upload_id}"
        os.replace(d, done)
        faults.step(faults.COMPLETE_ENDED)
        shutil.rmtree(done, ignore_errors=True)
        return self.stat(key)

    def abort_multipart(self, key: str, upload_id: str) -> None:
        with contextlib.suppress(ObjectNotFoundError):
            self._mp_info(key, upload_id)
            shutil.rmtree(self._mp_dir(upload_id), ignore_errors=True)

    def list_multipart(self, prefix: str = "") -> builtins.list[MultipartInfo]:
        out = []
        with contextlib.suppress(FileNotFoundError):
            for entry in os.scandir(self.root / "multipart"):
                try:
                    info = json.loads(Path(entry.path, "upload.json").read_text())
                    started = datetime.fromtimestamp(entry.stat().st_mtime, UTC)
                except (OSError, ValueError):
                    continue
                if info.get("key", "").startswith(prefix):
                    out.append(MultipartInfo(key=info["key"], upload_id=entry.name,
                                             initiated=started))
        return sorted(out, key=lambda m: (m.key, m.upload_id))

    # signed URLs served by the API
    def _sign(self, method: str, key: str, expires: int, upload_id: str = "",
              part: int = 0, size: int | None = None) -> str:
        length = "" if size is None else str(size)
        msg = f"{method}\n{key}\n{expires}\n{upload_id}\n{part}\n{length}".encode()
        return hmac.new(self._secret, msg, hashlib.sha256).hexdigest()

    def _url(self, key: str, query: dict[str, Any]) -> str:
        return f"{self.base_url}{BLOB_ROUTE}{quote(check_key(key))}?{urlencode(query)}"

    def presign_get(self, key: str, ttl_s: int, *, filename: str | None = None) -> str:
        expires = int(time.time()) + int(ttl_s)
        return self._url(key, {"expires": expires, "sig": self._sign("GET", key, expires)})

    def presign_put(self, key: str, ttl_s: int, *, size: int) -> str:
        expires = int(time.time()) + int(ttl_s)
        return self._url(key, {"size": size, "expires": expires,
                               "sig": self._sign("PUT", key, expires, size=size)})

    def presign_upload_part(self, key: str, upload_id: str, n: int, ttl_s: int, *,
                            size: int) -> str:
        expires = int(time.time()) + int(ttl_s)
        return self._url(key, {"upload_id": upload_id, "part": n, "size": size,
                               "expires": expires,
                               "sig": self._sign("PUT", key, expires, upload_id, n, size)})

    def verify(self, method: str, key: str, *, expires: int, sig: str, upload_id: str = "",
               part: int = 0, size: int | None = None, now: float | None = None) -> bool:
        """True if ``sig`` was made by this store for that request and has not expired.

        A PUT's URL names the body's exact ``size``; the caller enforces it on the body."""
        if (now if now is not None else time.time()) > expires:
            return False
        want = self._sign(method, key, expires, upload_id, part, size)
        return hmac.compare_digest(want, sig or "")

    def check(self) -> None:
        if not (self.root / "data").is_dir():
            raise OSError(f"the object folder {self.root / 'data'} is missing")
        fd, probe = tempfile.mkstemp(dir=self.root / "tmp")  # raises when it is not writable
        os.close(fd)
        os.unlink(probe)


class _ConcatReader(io.RawIOBase):
    """Read several files one after the other as one stream."""

    def __init__(self, paths: list[Path]) -> None:
        self._paths = list(paths)
        self._f: BinaryIO | None = None

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        while True:
            if self._f is None:
                if not self._paths:
                    return b""
                p = self._paths.pop(0)
                try:
                    self._f = open(p, "rb")  # closed when exhausted
                except FileNotFoundError:
                    raise PirqaInputError(f"part {int(p.name)} was never uploaded",
                                          source="parts") from None
            chunk = self._f.read(size if size and size > 0 else CHUNK)
            if chunk:
                return chunk
            self._f.close()
            self._f = None

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
        super().close()


# ------------------------------------------------------------------------------------------ S3


class S3Store(ObjectStore):
    """Objects in one bucket of an S3 server (MinIO, SeaweedFS, AWS) via the MinIO SDK."""

    min_part_size = 5 * 1024 * 1024  # the S3 rule; MinIO and SeaweedFS enforce it

    def __init__(self, *, endpoint: str, access_key: str, secret_key: str, bucket: str,
                 secure: bool = False, region: str | None = None,
                 create_bucket: bool = True, public_endpoint: str = "") -> None:
        from minio import Minio

        endpoint = re.sub(r"^https?://", "", endpoint).rstrip("/")
        self.client = Minio(endpoint, access_key=access_key or None,
                            secret_key=secret_key or None, secure=secure,
                            region=region or None)
        # presigned URLs go to clients: sign them for the address clients reach (a host
        # name inside a Docker network, minio:9000, is no use outside it). Signing needs no
        # request, given the region.
        self.presigner = self.client
        if public_endpoint:
            public_secure = not public_endpoint.startswith("http://") and (
                public_endpoint.startswith("https://") or secure)
            self.presigner = Minio(re.sub(r"^https?://", "", public_endpoint).rstrip("/"),
                                   access_key=access_key or None, secret_key=secret_key or None,
                                   secure=public_secure, region=region or "us-east-1")
        self.bucket = bucket
        if create_bucket:
            self.ensure_bucket()

    def ensure_bucket(self) -> None:
        from minio.error import S3Error

        if not self.client.bucket_exists(self.bucket):
            try:
                self.client.make_bucket(self.bucket)
            except S3Error as exc:  # created by another process meanwhile
                if exc.code not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                    raise

    @staticmethod
    def _not_found(exc: Exception, what: str) -> Exception:
        from minio.error import S3Error

        if isinstance(exc, S3Error) and exc.code in ("NoSuchKey", "NoSuchUpload",
                                                     "NoSuchObject", "NotFound"):
            return ObjectNotFoundError(f"no {what}")
        return exc

    def put_stream(self, key: str, stream: IO[bytes], length: int, *,
                   content_type: str = DEFAULT_TYPE) -> ObjectInfo:
        self.client.put_object(self.bucket, check_key(key), cast(BinaryIO, stream), length,
                               content_type=content_type, part_size=16 * CHUNK)
        return self.stat(key)

    def put_file(self, key: str, path: str | os.PathLike[str], *,
                 content_type: str | None = None) -> ObjectInfo:
        ctype = content_type or mimetypes.guess_type(str(path))[0] or DEFAULT_TYPE
        self.client.fput_object(self.bucket, check_key(key), str(path), content_type=ctype,
                                part_size=16 * CHUNK)
        return self.stat(key)

    @contextlib.contextmanager
    def open_stream(self, key: str) -> Iterator[IO[bytes]]:
        try:
            resp = self.client.get_object(self.bucket, check_key(key))
        except Exception as exc:
            raise self._not_found(exc, f"object {key!r}") from exc
        try:
            yield cast(IO[bytes], resp)  # urllib3 response: .read(n) streams
        finally:
            resp.close()
            resp.release_conn()

    def get_range(self, key: str, offset: int, length: int) -> bytes:
        if length <= 0:
            return b""
        try:
            resp = self.client.get_object(self.bucket, check_key(key), offset=offset,
                                          length=length)
        except Exception as exc:
            raise self._not_found(exc, f"object {key!r}") from exc
        try:
            return resp.read()
        finally:
            resp.close()
            resp.release_conn()

    def get_file(self, key: str, path: str | os.PathLike[str]) -> ObjectInfo:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        try:
            self.client.fget_object(self.bucket, check_key(key), str(path))
        except Exception as exc:
            raise self._not_found(exc, f"object {key!r}") from exc
        return self.stat(key)

    def stat(self, key: str) -> ObjectInfo:
        try:
            obj = self.client.stat_object(self.bucket, check_key(key))
        except Exception as exc:
            raise self._not_found(exc, f"object {key!r}") from exc
        return ObjectInfo(key=key, size=int(obj.size or 0), etag=(obj.etag or "").strip('"'),
                          content_type=obj.content_type or DEFAULT_TYPE,
                          last_modified=obj.last_modified)

    def delete(self, key: str) -> None:
        self.client.remove_object(self.bucket, check_key(key))

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        out = [ObjectInfo(key=o.object_name, size=int(o.size or 0),
                          etag=(o.etag or "").strip('"'), last_modified=o.last_modified)
               for o in self.client.list_objects(self.bucket, prefix=prefix or None,
                                                 recursive=True)
               if not o.is_dir]
        return sorted(out, key=lambda i: i.key)

    def delete_prefix(self, prefix: str) -> int:
        from minio.deleteobjects import DeleteObject

        if not prefix:
            raise PirqaInputError("refusing to delete every object: give a prefix",
                                  source="prefix")
        keys = [i.key for i in self.list(prefix)]
        errors = list(self.client.remove_objects(self.bucket, (DeleteObject(k) for k in keys)))
        if errors:
            raise OSError(f"could not delete {len(errors)} objects under {prefix!r}: "
                          f"{errors[0]}")
        return len(keys)

    def create_multipart(self, key: str, *, content_type: str = DEFAULT_TYPE) -> str:
        return self.client._create_multipart_upload(self.bucket, check_key(key),
                                                    {"Content-Type": content_type})

    def upload_part(self, key: str, upload_id: str, n: int, stream: IO[bytes],
                    length: int) -> PartInfo:
        if not 1 <= n <= 10000:
            raise PirqaInputError(f"part number must be between 1 and 10000, got {n}",
                                  source="n")
        buf = io.BytesIO()
        _copy(stream, buf, length)
        try:
            etag = self.client._upload_part(self.bucket, check_key(key), buf.getvalue(), None,
                                            upload_id, n)
        except Exception as exc:
            raise self._not_found(exc, f"multipart upload {upload_id!r}") from exc
        return PartInfo(n=n, etag=etag.strip('"'), size=length)

    def list_parts(self, key: str, upload_id: str) -> builtins.list[PartInfo]:
        parts: builtins.list[Any] = []  # minio's Part rows
        marker: str | None = None
        while True:
            try:
                res = self.client._list_parts(self.bucket, check_key(key), upload_id,
                                              max_parts=1000, part_number_marker=marker)
            except Exception as exc:
                raise self._not_found(exc, f"multipart upload {upload_id!r}") from exc
            parts += res.parts
            if not res.is_truncated or not res.next_part_number_marker:
                break
            marker = res.next_part_number_marker
        # some servers (SeaweedFS) list every version of a part sent twice: keep the newest
        newest: dict[int, Any] = {}
        for p in parts:
            old = newest.get(p.part_number)
            if old is None or (p.last_modified and old.last_modified
                               and p.last_modified >= old.last_modified):
                newest[p.part_number] = p
        return [PartInfo(n=n, etag=p.etag, size=int(p.size or 0))
                for n, p in sorted(newest.items())]

    def complete_multipart(self, key: str, upload_id: str,
                           parts: Iterable[PartInfo] | None = None) -> ObjectInfo:
        from minio.datatypes import Part

        chosen = list(parts) if parts is not None else self.list_parts(key, upload_id)
        if not chosen:
            raise PirqaInputError("a multipart upload needs at least one part", source="parts")
        try:
            self.client._complete_multipart_upload(
                self.bucket, check_key(key), upload_id,
                [Part(part_number=p.n, etag=p.etag) for p in sorted(chosen, key=lambda p: p.n)])
        except Exception as exc:
            raise self._not_found(exc, f"multipart upload {upload_id!r}") from exc
        faults.step(faults.COMPLETE_JOINED)  # S3 joined the parts; the answer is not used yet
        return self.stat(key)

    def abort_multipart(self, key: str, upload_id: str) -> None:
        with contextlib.suppress(ObjectNotFoundError):
            try:
                self.client._abort_multipart_upload(self.bucket, check_key(key), upload_id)
            except Exception as exc:
                raise self._not_found(exc, f"multipart upload {upload_id!r}") from exc

    def list_multipart(self, prefix: str = "") -> builtins.list[MultipartInfo]:
        out: builtins.list[MultipartInfo] = []
        key_marker: str | None = None
        id_marker: str | None = None
        while True:
            res = self.client._list_multipart_uploads(self.bucket, prefix=prefix or None,
                                                      key_marker=key_marker,
                                                      upload_id_marker=id_marker,
                                                      max_uploads=1000)
            out += [MultipartInfo(key=u.object_name, upload_id=u.upload_id or "",
                                  initiated=u.initiated_time) for u in res.uploads]
            if not res.is_truncated or not res.uploads:
                break
            # the SDK mislays NextUploadIdMarker: continue after the last upload listed
            key_marker, id_marker = res.uploads[-1].object_name, res.uploads[-1].upload_id
        return sorted(out, key=lambda m: (m.key, m.upload_id))

    def presign_get(self, key: str, ttl_s: int, *, filename: str | None = None) -> str:
        headers: dict[str, str | list[str] | tuple[str]] | None = (
            {"response-content-disposition": f'attachment; filename="{filename}"'}
            if filename else None)
        return self.presigner.presigned_get_object(self.bucket, check_key(key),
                                                   expires=timedelta(seconds=ttl_s),
                                                   response_headers=headers)

    def presign_put(self, key: str, ttl_s: int, *, size: int) -> str:
        return self._presign_sized_put(key, ttl_s, size, {})

    def presign_upload_part(self, key: str, upload_id: str, n: int, ttl_s: int, *,
                            size: int) -> str:
        return self._presign_sized_put(key, ttl_s, size,
                                       {"uploadId": upload_id, "partNumber": str(n)})

    def _presign_sized_put(self, key: str, ttl_s: int, size: int,
                           query: dict[str, str]) -> str:
        """A SigV4 query-string signature over ``content-length`` and ``host``.

        The SDK's presigner signs ``host`` only, so any body length would be accepted; with
        ``content-length`` among the signed headers the S3 server recomputes the signature
        from the request's own Content-Length and refuses (403) any other length, and a
        chunked body without one."""
        from urllib.parse import urlunsplit

        from minio import signer
        from minio import time as mtime
        from minio.helpers import queryencode, sha256_hash

        if not 1 <= int(ttl_s) <= 604800:
            raise PirqaInputError("a presigned URL lives 1 s to 7 days", source="ttl_s")
        client = self.presigner
        region = client._get_region(self.bucket)
        creds = client._provider.retrieve() if client._provider else None
        if creds is None:
            raise PirqaInputError("presigned URLs need S3 credentials", source="s3_access_key")
        if creds.session_token:
            query = {**query, "X-Amz-Security-Token": creds.session_token}
        params: dict[str, str | list[str] | tuple[str]] = dict(query)
        url = client._base_url.build(method="PUT", region=region, bucket_name=self.bucket,
                                     object_name=check_key(key), query_params=params)
        date = mtime.utcnow()
        scope = signer._get_scope(date, region, "s3")
        signed_headers = "content-length;host"
        q = (url.query + "&" if url.query else "") + (
            "X-Amz-Algorithm=AWS4-HMAC-SHA256"
            f"&X-Amz-Credential={queryencode(creds.access_key + '/' + scope)}"
            f"&X-Amz-Date={mtime.to_amz_date(date)}"
            f"&X-Amz-Expires={int(ttl_s)}"
            f"&X-Amz-SignedHeaders={queryencode(signed_headers)}")
        canonical = (f"PUT\n{url.path or '/'}\n{signer._get_canonical_query_string(q)}\n"
                     f"content-length:{int(size)}\nhost:{url.netloc}\n\n"
                     f"{signed_headers}\nUNSIGNED-PAYLOAD")
        to_sign = signer._get_string_to_sign(date, scope, sha256_hash(canonical))
        signature = signer._get_signature(
            signer._get_signing_key(creds.secret_key, date, region, "s3"), to_sign)
        return urlunsplit(url._replace(query=q + "&X-Amz-Signature=" + signature))

    def check(self) -> None:
        self.client.bucket_exists(self.bucket)


def make_store(*, s3_endpoint: str, s3_access_key: str, s3_secret_key: str, s3_bucket: str,
               s3_secure: bool, local_root: str | os.PathLike[str], secret_key: str,
               s3_region: str = "", s3_public_endpoint: str = "") -> ObjectStore:
    """Build the store the settings describe: S3 if an endpoint is given, else a local folder."""
    if s3_endpoint:
        return S3Store(endpoint=s3_endpoint, access_key=s3_access_key, secret_key=s3_secret_key,
                       bucket=s3_bucket, secure=s3_secure, region=s3_region,
                       public_endpoint=s3_public_endpoint)
    return LocalStore(local_root, secret_key=secret_key)


def store_from_settings(settings: Any) -> ObjectStore:
    """Build the store of a :class:`pirqa.config.Settings` (for service start-up code)."""
    return make_store(s3_endpoint=settings.s3_endpoint, s3_access_key=settings.s3_access_key,
                      s3_secret_key=settings.s3_secret_key, s3_bucket=settings.s3_bucket,
                      s3_secure=settings.s3_secure, s3_region=settings.s3_region,
                      s3_public_endpoint=settings.s3_public_endpoint,
                      local_root=settings.objects_dir, secret_key=resolve_secret_key(settings))


def resolve_secret_key(settings: Any) -> str:
    """The settings' secret key, or one made once and kept in ``data_dir/secret_key``."""
    if settings.secret_key:
        return settings.secret_key
    path = Path(settings.data_dir) / "secret_key"
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return path.read_text().strip()
    except FileNotFoundError:
        pass
    key = os.urandom(32).hex()
    fd, tmp = tempfile.mkstemp(dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(key)
    os.chmod(tmp, 0o600)
    try:
        os.link(tmp, path)  # fails if another process made it first: use theirs
    except FileExistsError:
        pass
    finally:
        os.unlink(tmp)
    return path.read_text().strip()


class RangedObject(io.RawIOBase):
    """A read-only, seekable file over one stored object: each read is a range request.

    What a COPC reader needs to fetch a structure's octree nodes without downloading the
    survey. ``requests`` and ``bytes_read`` count what was fetched.
    """

    def __init__(self, store: ObjectStore, key: str, size: int | None = None) -> None:
        super().__init__()
        self.store, self.key = store, key
        self.size = store.stat(key).size if size is None else int(size)
        self.pos = 0
        self.requests = 0
        self.bytes_read = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self.pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.pos, io.SEEK_END: self.size}[whence]
        if base + offset < 0:
            raise ValueError("negative seek position")
        self.pos = base + offset
        return self.pos

    def readinto(self, buffer) -> int:
        want = min(len(buffer), max(self.size - self.pos, 0))
        if want == 0:
            return 0
        data = self.store.get_range(self.key, self.pos, want)
        self.requests += 1
        self.bytes_read += len(data)
        buffer[:len(data)] = data
        self.pos += len(data)
        return len(data)
