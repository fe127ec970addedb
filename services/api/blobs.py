"""The local store's presigned URLs, served by the API (the S3 backend needs none of this).

``GET /v1/blobs/<key>?expires=..&sig=..`` downloads an object; ``PUT`` with ``upload_id`` and
``part`` stores one multipart part; ``PUT`` without them stores a whole object. The HMAC in
``sig`` covers the method, the key, the expiry and the part, so a URL opens one object, one way,
for minutes.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from pirqa.storage import LocalStore
from services.api.deps import SettingsDep, StoreDep
from services.api.errors import Forbidden, Invalid, NotFound, error_responses
from services.api.uploads.routes import spool_body

router = APIRouter(tags=["blobs"], include_in_schema=False,
                   responses=error_responses(403, 404))

_DENIED = "the link is invalid or has expired; ask the API for a new one"


def _local(store) -> LocalStore:
    if not isinstance(store, LocalStore):
        raise NotFound("this installation serves downloads from its object store directly")
    return store


@router.get("/v1/blobs/{key:path}")
def get_blob(key: str, store: StoreDep, expires: Annotated[int, Query()] = 0,
             sig: Annotated[str, Query()] = "") -> FileResponse:
    local = _local(store)
    if not local.verify("GET", key, expires=expires, sig=sig):
        raise Forbidden(_DENIED)
    info = local.stat(key)  # 404 when gone
    return FileResponse(local.root / "data" / key, media_type=info.content_type,
                        filename=key.rsplit("/", 1)[-1])


@router.put("/v1/blobs/{key:path}")
async def put_blob(key: str, request: Request, store: StoreDep, settings: SettingsDep,
                   expires: Annotated[int, Query()] = 0, sig: Annotated[str, Query()] = "",
                   upload_id: Annotated[str, Query()] = "",
                   part: Annotated[int, Query(ge=0, le=10000)] = 0,
                   size: Annotated[int, Query(ge=0)] = -1) -> dict[str, object]:
    local = _local(store)
    if size < 0 or not local.verify("PUT", key, expires=expires, sig=sig,
                                    upload_id=upload_id, part=part, size=size):
        raise Forbidden(_DENIED)
    # the signed size, not max_upload_bytes: the quota counted the size the URL was made for
    what = f"part {part}" if upload_id else "the body"
    spool, got, digest = await spool_body(request, limit=min(size, settings.max_upload_bytes),
                                          what=what)
    with spool:
        if got != size:
            raise Invalid(f"{what} must have exactly {size} bytes, got {got}; send it again "
                          "with the size this link was made for")
        if upload_id:
            info = await run_in_threadpool(local.upload_part, key, upload_id, part, spool, got)
            return {"n": info.n, "size_bytes": info.size, "etag": info.etag, "sha256": digest}
        obj = await run_in_threadpool(lambda: local.put_stream(key, spool, got))
        return {"key": key, "size_bytes": obj.size, "etag": obj.etag, "sha256": digest}
