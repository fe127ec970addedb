from __future__ import annotations

import math
import mimetypes
from datetime import timedelta
from typing import IO, Any

import sqlalchemy as sa
from sqlalchemy import Select, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from pirqa import faults
from pirqa.db import Job, Site, Upload, UploadPart, new_id, utcnow
from pirqa.storage import ObjectNotFoundError, ObjectStore, PartInfo, preview_key, upload_key
from services.api.errors import ApiError, Conflict, Invalid, TooLarge
from services.api.quotas import check_storage
from services.api.uploads.schemas import UploadCreate

MAX_PARTS = 10000  # the S3 limit
MiB = 1024 * 1024
PREVIEW_PENDING, PREVIEW_READY, PREVIEW_FAILED = "pending", "ready", "failed"


class CommitFinished(Conflict):
    """A part arrived for an upload whose interrupted commit this request finished."""


def choose_part_size(size_bytes: int, *, part_size: int, min_part_size: int) -> int:
    """The configured part size, raised to the store's minimum and to fit in 10000 parts."""
    size = max(part_size, min_part_size)
    if math.ceil(size_bytes / size) > MAX_PARTS:
        size = math.ceil(math.ceil(size_bytes / MAX_PARTS) / MiB) * MiB
    return size


def expected_part_size(upload: Upload, n: int) -> int:
    """Bytes part ``n`` must have; raises 422 for a part number past the end."""
    count = upload.part_count
    if not 1 <= n <= count:
        raise Invalid(f"part {n} is out of range: this upload of {upload.size_bytes} bytes has "
                      f"parts 1 to {count} of {upload.part_size} bytes")
    if n < count:
        return upload.part_size
    return upload.size_bytes - upload.part_size * (count - 1)


def _fmt_numbers(ns: list[int]) -> str:
    shown = ", ".join(str(n) for n in ns[:10])
    return shown + (f" and {len(ns) - 10} more" if len(ns) > 10 else "")


def get(session: Session, *, team_id: str, upload_id: str, lock: bool = False) -> Upload | None:
    stmt = select(Upload).where(Upload.id == upload_id)
    if lock:
        stmt = stmt.with_for_update()
    row = session.scalars(stmt).first()
    return row if row is not None and row.team_id == team_id else None


def uploads_query(*, team_id: str) -> Select:
    """The team's uploads, oldest first."""
    return select(Upload).where(Upload.team_id == team_id).order_by(Upload.created_at, Upload.id)


def create(session: Session, *, team_id: str, body: UploadCreate, store: ObjectStore,
           part_size: int, max_upload_bytes: int) -> Upload:
    """Register an upload and start its multipart upload in the store."""
    if body.size_bytes > max_upload_bytes:
        raise TooLarge(f"the file has {body.size_bytes} bytes but uploads may have at most "
                       f"{max_upload_bytes} bytes; split the cloud or ask an operator to raise "
                       "the limit")
    check_storage(session, team_id=team_id, adding=body.size_bytes)  # locks the team row
    upload_id = new_id()
    key = upload_key(team_id, upload_id, body.filename)
    ctype = mimetypes.guess_type(body.filename)[0] or "application/octet-stream"
    multipart_id = store.create_multipart(key, content_type=ctype)
    row = Upload(id=upload_id, team_id=team_id, filename=body.filename, state="created",
                 size_bytes=body.size_bytes, sha256=body.sha256.lower(), object_key=key,
                 part_size=choose_part_size(body.size_bytes, part_size=part_size,
                                            min_part_size=store.min_part_size),
                 multipart_id=multipart_id, created_at=utcnow())
    session.add(row)
    session.commit()
    return row


def require_open(upload: Upload) -> None:
    if upload.state == "committed":
        raise Conflict(f"upload {upload.id} is committed already; its parts cannot change "
                       "(create a new upload to send another file)")
    if upload.state == "aborted":
        raise Conflict(f"upload {upload.id} was deleted; create a new upload")


def put_part(session: Session, *, upload: Upload, n: int, stream: IO[bytes], length: int,
             sha256: str, store: ObjectStore) -> UploadPart:
    """Send part ``n`` to the store and record it; sending a part again replaces it."""
    require_open(upload)
    expected = expected_part_size(upload, n)
    if length != expected:
        raise Invalid(f"part {n} must have exactly {expected} bytes, got {length}")
    try:
        info = store.upload_part(upload.object_key, upload.multipart_id or "", n, stream,
                                 length)
    except ObjectNotFoundError:
        # the multipart upload is gone (a commit crashed after joining the parts): finish
        # that commit if the joined object is the declared file, else start the parts over
        if _recover(session, upload=upload, store=store):
            raise CommitFinished(f"upload {upload.id} is committed already (an interrupted "
                                 "commit was finished); its parts cannot change") from None
        stream.seek(0)
        info = store.upload_part(upload.object_key, upload.multipart_id or "", n, stream,
                                 length)
    return _record_part(session, upload_id=upload.id, n=n, size=length, etag=info.etag,
                        sha256=sha256)


def _record_part(session: Session, *, upload_id: str, n: int, size: int, etag: str,
                 sha256: str) -> UploadPart:
    for _ in range(2):
        part = session.get(UploadPart, (upload_id, n), populate_existing=True)
        if part is None:
            part = UploadPart(upload_id=upload_id, n=n)
            session.add(part)
        part.size_bytes, part.etag, part.sha256, part.received_at = size, etag, sha256, utcnow()
        try:
            session.commit()
            return part
        except IntegrityError:  # the same part sent twice at once: the other row exists now
            session.rollback()
    raise RuntimeError(f"could not record part {n} of upload {upload_id}")


def presign_part(*, upload: Upload, n: int, store: ObjectStore,
                 ttl_s: int) -> tuple[str, int, object]:
    """A URL that accepts a PUT of part ``n`` for ``ttl_s`` seconds; (url, size, expiry)."""
    require_open(upload)
    size = expected_part_size(upload, n)
    url = store.presign_upload_part(upload.object_key, upload.multipart_id or "", n, ttl_s,
                                    size=size)
    return url, size, utcnow() + timedelta(seconds=ttl_s)


def _joined_object_matches(upload: Upload, store: ObjectStore) -> bool:
    """True if the upload's object exists and is the file declared at create (size, sha256)."""
    try:
        info = store.stat(upload.object_key)
    except ObjectNotFoundError:
        return False
    return info.size == upload.size_bytes and store.sha256(upload.object_key) == upload.sha256


def _mark_committed(session: Session, *, upload: Upload) -> Upload:
    upload.state = "committed"
    upload.committed_at = utcnow()
    upload.multipart_id = None
    # the projector renders the top-down preview once the caller sends the request
    upload.preview_state, upload.preview_sent_at = PREVIEW_PENDING, upload.committed_at
    session.commit()
    return upload


def _recover(session: Session, *, upload: Upload, store: ObjectStore) -> bool:
    """After the multipart upload vanished: True (and committed) if the joined object is the
    declared file; else the object is dropped, a new multipart upload started (the recorded
    parts are gone with the old one) and False."""
    if _joined_object_matches(upload, store):
        _mark_committed(session, upload=upload)
        return True
    _restart(session, upload=upload, store=store)
    return False


def commit(session: Session, *, upload: Upload, store: ObjectStore) -> Upload:
    """Join the parts and check size and sha256; on a mismatch the parts are discarded.

    Idempotent and resumable: the database row is written last, so a crash at any step
    leaves either the parts (commit again: they are joined again) or the joined object with
    no multipart upload (commit again: the object is checked and the row committed)."""
    if upload.state == "committed":
        return upload
    require_open(upload)
    count = upload.part_count
    try:
        listed = store.list_parts(upload.object_key, upload.multipart_id or "")
    except ObjectNotFoundError:
        if _recover(session, upload=upload, store=store):
            return upload
        raise Conflict(f"the parts of upload {upload.id} were lost (an earlier commit was "
                       "interrupted and its joined file did not match); upload every part "
                       "again and commit", code="parts_missing") from None
    stored = {p.n: p for p in listed}
    recorded = {p.n: p for p in upload.parts}
    missing = [n for n in range(1, count + 1) if n not in stored and n not in recorded]
    if missing:
        raise Conflict(f"part{'s' if len(missing) > 1 else ''} {_fmt_numbers(missing)} of "
                       f"{count} {'have' if len(missing) > 1 else 'has'} not been uploaded; "
                       "upload them and commit again", code="parts_missing")
    chosen: list[PartInfo] = []
    for n in range(1, count + 1):
        have, mine = stored.get(n), recorded.get(n)
        size = have.size if have is not None else mine.size_bytes
        expected = expected_part_size(upload, n)
        if size != expected:
            raise Invalid(f"part {n} has {size} bytes but must have {expected}; upload it "
                          "again and commit", code="part_size_mismatch")
        # the API's own record is exact; a part sent to a presigned URL is known from the store
        chosen.append(PartInfo(n=n, etag=mine.etag if mine is not None else have.etag,
                               size=size))
    faults.step(faults.COMMIT_BEFORE_COMPLETE)
    info = store.complete_multipart(upload.object_key, upload.multipart_id or "", chosen)
    faults.step(faults.COMMIT_AFTER_COMPLETE)
    digest = store.sha256(upload.object_key)
    if info.size != upload.size_bytes or digest != upload.sha256:
        _restart(session, upload=upload, store=store)
        raise Invalid(f"the uploaded bytes ({info.size} bytes, sha256 {digest}) do not match "
                      f"the file declared when the upload was created ({upload.size_bytes} "
                      f"bytes, sha256 {upload.sha256}); the parts were discarded: upload every "
                      "part again and commit", code="checksum_mismatch")
    return _mark_committed(session, upload=upload)


def _restart(session: Session, *, upload: Upload, store: ObjectStore) -> None:
    store.delete(upload.object_key)
    ctype = mimetypes.guess_type(upload.filename)[0] or "application/octet-stream"
    upload.multipart_id = store.create_multipart(upload.object_key, content_type=ctype)
    for part in list(upload.parts):
        session.delete(part)
    session.commit()
    session.refresh(upload)


def delete(session: Session, *, upload: Upload, store: ObjectStore) -> None:
    """Abort the multipart upload or delete the object; the row stays as ``aborted``. Its
    index job goes with it (and the COPC index it stored), and no site keeps it as survey
    (nor waits for it to become one)."""
    if upload.state == "created" and upload.multipart_id:
        store.abort_multipart(upload.object_key, upload.multipart_id)
    store.delete(upload.object_key)
    store.delete(preview_key(upload.object_key))
    upload.state = "aborted"
    upload.aborted_at = utcnow()
    upload.multipart_id = None
    for part in list(upload.parts):
        session.delete(part)
    index_jobs = list(session.scalars(sa.select(Job.id).where(Job.upload_id == upload.id,
                                                              Job.kind == "index")))
    if index_jobs:
        session.execute(sa.delete(Job).where(Job.id.in_(index_jobs))
                        .execution_options(synchronize_session=False))
    for column in (Site.survey_upload_id, Site.pending_survey_upload_id):
        session.execute(sa.update(Site).where(column == upload.id).values({column: None})
                        .execution_options(synchronize_session=False))
    session.commit()
    for job_id in index_jobs:  # rows first, objects second (retention sweeps what is left)
        store.delete_prefix(f"teams/{upload.team_id}/jobs/{job_id}/")


def preview_due(session: Session, *, upload: Upload, resend_after_s: float) -> bool:
    """Whether the preview of committed ``upload`` should be sent to the projector now: never
    asked (committed before previews existed), or pending for longer than ``resend_after_s``
    (its message was lost). Records the send; the caller sends after the answer."""
    if upload.state != "committed":
        raise Conflict(f"upload {upload.id} is {upload.state}, not committed; its top-down "
                       "preview is rendered once it is committed", code="upload_not_committed")
    now = utcnow()
    stale = upload.preview_state == PREVIEW_PENDING and (
        upload.preview_sent_at is None
        or (now - upload.preview_sent_at).total_seconds() > resend_after_s)
    if upload.preview_state is not None and not stale:
        return False
    upload.preview_state, upload.preview_sent_at = PREVIEW_PENDING, now
    session.commit()
    return True


def preview_image(*, upload: Upload, store: ObjectStore) -> bytes:
    """The PNG of a ready preview; 409 while pending or failed."""
    if upload.state != "committed":
        raise Conflict(f"upload {upload.id} is {upload.state}, not committed; its top-down "
                       "preview is rendered once it is committed", code="upload_not_committed")
    if upload.preview_state != PREVIEW_READY or not upload.preview:
        why = f": {upload.preview_error}" if upload.preview_error else ""
        raise Conflict(f"the preview of upload {upload.id} is "
                       f"{upload.preview_state or 'not rendered'}{why}", code="preview_not_ready")
    try:
        return store.get_bytes(upload.preview["key"])
    except ObjectNotFoundError:
        raise ApiError(f"the preview image of upload {upload.id} is missing from the object "
                       "store; ask for /preview again in a while", status_code=503,
                       code="preview_missing") from None


def check_footprint_on(upload: Upload, footprint: dict) -> None:
    """422 (``footprint_outside_cloud``) if the footprint lies off the upload's cloud, as its
    preview's bounds tell; nothing to check while the preview is not ready."""
    if upload.preview_state != PREVIEW_READY or not (upload.preview or {}).get("cloud_bounds"):
        return
    check_footprint_within(footprint, upload.preview["cloud_bounds"], filename=upload.filename)


def check_footprint_within(footprint: dict, cloud_bounds: Any, *, filename: str) -> None:
    """:func:`check_footprint_on` with the upload's preview bounds already read."""
    from pirqa.errors import FootprintError
    from pirqa.mcop.footprint import check_within, parse_footprint

    try:
        check_within(parse_footprint(footprint, source="footprint"), cloud_bounds,
                     what=f"the cloud of {filename}")
    except FootprintError as exc:
        raise Invalid(exc.message, code="footprint_outside_cloud") from None
