from __future__ import annotations

import hashlib
import tempfile
from typing import IO, Annotated

from fastapi import APIRouter, BackgroundTasks, Path, Request, Response
from starlette.concurrency import run_in_threadpool

from pirqa.db import Upload
from pirqa.queue import send
from services.api.audit import service as audit
from services.api.deps import CurrentKey, SessionDep, SettingsDep, StoreDep, WriterKey
from services.api.deps import require_writer as _require_writer
from services.api.errors import COMMON_ERRORS, Invalid, error_responses, not_found
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.uploads import service
from services.api.uploads.schemas import (
    PartPublic,
    PresignedPart,
    PreviewPublic,
    UploadCreate,
    UploadPublic,
)

router = APIRouter(tags=["uploads"], responses=error_responses(*COMMON_ERRORS, 403, 404))

PartNumber = Annotated[int, Path(ge=1, le=service.MAX_PARTS)]
SPOOL_IN_MEMORY = 1024 * 1024


def _get(session, key, upload_id: str, *, lock: bool = False) -> Upload:
    row = service.get(session, team_id=key.team_id, upload_id=upload_id, lock=lock)
    if row is None:
        raise not_found("upload", upload_id)
    return row


def _for_write(session, key, upload_id: str, *, lock: bool = False) -> Upload:
    row = _get(session, key, upload_id, lock=lock)
    _require_writer(key)
    return row


def absolute(request: Request, url: str) -> str:
    """Make the local store's API-relative URLs absolute for the client."""
    return str(request.base_url).rstrip("/") + url if url.startswith("/") else url


async def spool_body(request: Request, *, limit: int, what: str) -> tuple[IO[bytes], int, str]:
    """Stream the request body to a spool file; return (file at 0, size, sha256 hex).

    More than ``limit`` bytes is refused as soon as they arrive.
    """
    spool = tempfile.SpooledTemporaryFile(max_size=SPOOL_IN_MEMORY)  # noqa: SIM115 - returned
    digest = hashlib.sha256()
    size = 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise Invalid(f"{what} must have exactly {limit} bytes; more were sent")
            digest.update(chunk)
            spool.write(chunk)
    except BaseException:
        spool.close()
        raise
    spool.seek(0)
    return spool, size, digest.hexdigest()


@router.post("/v1/uploads", response_model=UploadPublic, status_code=201,
             responses=error_responses(413, 422))
def create_upload(body: UploadCreate, key: WriterKey, session: SessionDep, store: StoreDep,
                  settings: SettingsDep) -> Upload:
    """Start an upload; the answer says the part size and how many parts to send.

    413 when the file is over the size limit or would take the team over its storage quota.
    """
    row = service.create(session, team_id=key.team_id, body=body, store=store,
                         part_size=settings.part_size,
                         max_upload_bytes=settings.max_upload_bytes)
    audit.record(session, key=key, action="upload.create", target_type="upload",
                 target_id=row.id, details={"filename": row.filename,
                                            "size_bytes": row.size_bytes})
    return row


@router.get("/v1/uploads", response_model=Page[UploadPublic], responses=LINK_HEADER)
def list_uploads(key: CurrentKey, session: SessionDep, paging: PagingDep) -> dict:
    """List the team's uploads, oldest first."""
    return paging.rows(session, service.uploads_query(team_id=key.team_id))


@router.get("/v1/uploads/{upload_id}", response_model=UploadPublic)
def read_upload(upload_id: str, key: CurrentKey, session: SessionDep) -> Upload:
    """Return an upload with the parts received so far."""
    return _get(session, key, upload_id)


@router.put("/v1/uploads/{upload_id}/parts/{n}", response_model=PartPublic,
            responses=error_responses(409, 422),
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/octet-stream": {"schema": {"type": "string",
                                                        "format": "binary"}}}}})
async def put_part(upload_id: str, n: PartNumber, request: Request, key: CurrentKey,
                   session: SessionDep, store: StoreDep) -> PartPublic:
    """Send part ``n`` (from 1) as the raw request body; sending it again replaces it."""
    upload = await run_in_threadpool(_for_write, session, key, upload_id)
    service.require_open(upload)
    expected = service.expected_part_size(upload, n)
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) != expected:
        raise Invalid(f"part {n} must have exactly {expected} bytes, got {declared}")
    spool, size, digest = await spool_body(request, limit=expected, what=f"part {n}")
    with spool:
        try:
            part = await run_in_threadpool(lambda: service.put_part(
                session, upload=upload, n=n, stream=spool, length=size, sha256=digest,
                store=store))
        except service.CommitFinished:
            await run_in_threadpool(_audit_commit, session, key, upload)
            await run_in_threadpool(send.send_preview, upload.id)
            raise
    return PartPublic(n=part.n, size_bytes=part.size_bytes, sha256=part.sha256, etag=part.etag)


@router.post("/v1/uploads/{upload_id}/parts/{n}/url", response_model=PresignedPart,
             responses=error_responses(409, 422))
def presign_part(upload_id: str, n: PartNumber, request: Request, key: CurrentKey,
                 session: SessionDep, store: StoreDep, settings: SettingsDep) -> PresignedPart:
    """Return a short-lived URL to PUT part ``n`` to directly (for big files)."""
    upload = _for_write(session, key, upload_id)
    url, size, expires_at = service.presign_part(upload=upload, n=n, store=store,
                                                 ttl_s=settings.presign_ttl_s)
    return PresignedPart(n=n, url=absolute(request, url), size_bytes=size,
                         expires_at=expires_at)


@router.post("/v1/uploads/{upload_id}/commit", response_model=UploadPublic,
             responses=error_responses(409, 422))
def commit_upload(upload_id: str, key: CurrentKey, session: SessionDep, store: StoreDep,
                  background: BackgroundTasks) -> Upload:
    """Join the parts and check the size and sha256; the upload is usable afterwards.

    The projector then renders its top-down preview (``GET .../preview``); a file that is not
    a readable cloud shows there (and in ``preview_state``/``preview_error``) as failed."""
    upload = _for_write(session, key, upload_id, lock=True)
    was = upload.state
    upload = service.commit(session, upload=upload, store=store)
    if was != "committed":
        _audit_commit(session, key, upload)
        background.add_task(send.send_preview, upload.id)
    return upload


@router.get("/v1/uploads/{upload_id}/preview", response_model=PreviewPublic,
            responses=error_responses(409))
def read_preview(upload_id: str, key: CurrentKey, session: SessionDep, settings: SettingsDep,
                 background: BackgroundTasks) -> PreviewPublic:
    """The committed upload's top-down view: its state, georeferencing and image URL.

    A footprint is drawn on it in the cloud's CRS. 409 while the upload is not committed."""
    upload = _get(session, key, upload_id)
    if service.preview_due(session, upload=upload,
                           resend_after_s=settings.preview_resend_after_s):
        background.add_task(send.send_preview, upload.id)
    meta = upload.preview or {}
    ready = upload.preview_state == service.PREVIEW_READY
    return PreviewPublic(
        upload_id=upload.id, state=upload.preview_state or service.PREVIEW_PENDING,
        error=upload.preview_error,
        image_url=f"/v1/uploads/{upload.id}/preview.png" if ready else None,
        **{k: meta.get(k) for k in ("width", "height", "cell_size", "extent", "cloud_bounds",
                                    "z_range", "points", "points_drawn", "crs")})


@router.get("/v1/uploads/{upload_id}/preview.png", responses={
    **error_responses(409), 200: {"content": {"image/png": {}}, "description": "the image"}})
def read_preview_image(upload_id: str, key: CurrentKey, session: SessionDep,
                       store: StoreDep) -> Response:
    """The top-down view as a PNG (transparent where no point fell); 409 until it is ready."""
    upload = _get(session, key, upload_id)
    return Response(service.preview_image(upload=upload, store=store), media_type="image/png",
                    headers={"Cache-Control": "private, max-age=3600"})


def _audit_commit(session, key, upload: Upload) -> None:
    audit.record(session, key=key, action="upload.commit", target_type="upload",
                 target_id=upload.id, details={"sha256": upload.sha256})


@router.delete("/v1/uploads/{upload_id}", status_code=204)
def delete_upload(upload_id: str, key: CurrentKey, session: SessionDep,
                  store: StoreDep) -> Response:
    """Abort an upload or delete a committed file."""
    upload = _for_write(session, key, upload_id)
    was = upload.state
    service.delete(session, upload=upload, store=store)
    audit.record(session, key=key, action="upload.delete", target_type="upload",
                 target_id=upload.id, details={"state": was, "filename": upload.filename})
    return Response(status_code=204)
