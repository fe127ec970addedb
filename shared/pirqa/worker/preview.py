"""The top-down preview of a committed upload, rendered by the projector at commit.

A person draws a structure's footprint on it (the web app), whatever the cloud's format: the
browser cannot decode LAS/LAZ, and a survey of tens of millions of points should not be
shipped to it. The cloud is read chunk by chunk (:mod:`pirqa.io.chunks`): a COPC upload by
range requests on its coarse octree levels only, any other file downloaded once and streamed
through, so the worker's memory is the image's, not the survey's.

The PNG goes to ``teams/<team>/uploads/<upload>/preview/topdown.png`` (deleted with the upload,
swept by retention with it); the upload row keeps the state, the georeferencing and, for a file
that is not a cloud, the reason in a sentence. Rendering twice writes the same object and row.
"""

from __future__ import annotations

import io
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Any

from pirqa.errors import PirqaInputError

log = logging.getLogger("pirqa.preview")

PREVIEW_NAME = "topdown.png"
PREVIEW_TYPE = "image/png"
PENDING, READY, FAILED = "pending", "ready", "failed"  # Upload.preview_state


def render_upload_preview(session_scope, store, upload_id: str, *, max_px: int,
                          work_root: Path | None = None) -> dict[str, Any] | None:
    """Render and store the preview of committed upload ``upload_id``; return its metadata.

    ``session_scope()`` opens a database session (a context manager). A file that is not a
    readable cloud marks the preview failed with the reader's sentence and returns None; a
    fault of the store or the database propagates (the task retries it).
    """
    from pirqa.db import Upload, utcnow

    with session_scope() as session:
        upload = session.get(Upload, upload_id)
        if upload is None or upload.state != "committed":
            log.info("preview of upload %s skipped: it is %s", upload_id,
                     "gone" if upload is None else upload.state)
            return None
        key, filename = upload.object_key, upload.filename
    try:
        meta = _render(store, key, filename, max_px=max_px, work_root=work_root)
    except PirqaInputError as exc:
        with session_scope() as session:
            upload = session.get(Upload, upload_id)
            if upload is not None:
                upload.preview_state, upload.preview_error = FAILED, exc.message
                upload.preview = None
                session.commit()
        log.info("preview of upload %s failed: %s", upload_id, exc.message)
        return None
    with session_scope() as session:
        upload = session.get(Upload, upload_id)
        if upload is None or upload.state != "committed":  # deleted meanwhile: drop the image
            store.delete(meta["key"])
            return None
        upload.preview_state, upload.preview, upload.preview_error = READY, meta, None
        upload.preview_sent_at = upload.preview_sent_at or utcnow()
        session.commit()
    return meta


def _render(store, key: str, filename: str, *, max_px: int,
            work_root: Path | None) -> dict[str, Any]:
    from PIL import Image

    from pirqa.io.chunks import open_chunks, open_copc_chunks
    from pirqa.io.copc import COPC_HEAD_BYTES, is_copc_head
    from pirqa.storage import ObjectNotFoundError, RangedObject, preview_key
    from pirqa.topdown import render_topdown
    from pirqa.worker.inputs import _suffix

    work = Path(tempfile.mkdtemp(prefix="pirqa-preview-", dir=work_root))
    try:
        try:
            head = store.get_range(key, 0, COPC_HEAD_BYTES)
            if is_copc_head(head):
                size = store.stat(key).size
                chunked = open_copc_chunks(
                    lambda: io.BufferedReader(RangedObject(store, key, size), buffer_size=1 << 16),
                    resolution=lambda lo, hi: max(hi[0] - lo[0], hi[1] - lo[1]) / max_px,
                    name=filename)
                how = "copc"
            else:
                local = work / ("cloud" + _suffix(filename))
                store.get_file(key, local)
                chunked = open_chunks(local, name=filename)
                how = "download"
        except ObjectNotFoundError:
            raise PirqaInputError("the uploaded file is no longer in the object store",
                                  source=filename) from None
        # a COPC read stops at the level of the pixel size already: no density to correct
        view = render_topdown(chunked.lo, chunked.hi, chunked.chunks(), max_px=max_px,
                              points=None if how == "copc" else chunked.count)
        png = work / PREVIEW_NAME
        # the image's row 0 is the north edge (pirqa.topdown), as PNG's first row
        Image.fromarray(view.rgba, mode="RGBA").save(png, optimize=True)
        target = preview_key(key)
        store.put_file(target, png, content_type=PREVIEW_TYPE)
        meta = view.meta()
        meta.update(key=target, size_bytes=png.stat().st_size, points=chunked.count,
                    crs=chunked.crs, read=how)
        return meta
    finally:
        shutil.rmtree(work, ignore_errors=True)

