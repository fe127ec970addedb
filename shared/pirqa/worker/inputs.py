"""A job's inputs: its upload and structure rows, and the committed cloud they point to.

Shared by the projection and completion workers: both read the structure's footprint and the
committed upload of a survey, then fetch and read the cloud through the object store.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pirqa.errors import PirqaInputError
from pirqa.queue.app import db_session
from pirqa.queue.task import JobContext
from pirqa.worker.results import record_result

if TYPE_CHECKING:
    from pirqa.cloud import PointCloud


@dataclass(frozen=True)
class JobInput:
    """The rows a projection or completion needs, read once: plain values, no session."""

    upload_key: str
    upload_filename: str
    footprint: dict[str, Any]
    expected_height_m: float | None
    crs: str | None
    team_max_points: int | None = None  # the team's quota_job_points
    index_key: str | None = None  # the upload's COPC index (its index job's artifact)


def load_input(upload_id: str | None, structure_id: str | None) -> JobInput:
    """Read the upload and structure of a job that reads a cloud (both must still exist)."""
    from pirqa.db import Site, Structure, Team, Upload
    from pirqa.jobs import survey_index

    if not upload_id:
        raise PirqaInputError("the job needs an upload_id (a committed cloud upload)",
                              source="upload_id")
    if not structure_id:
        raise PirqaInputError("the job needs a structure_id (the footprint to project)",
                              source="structure_id")
    with db_session() as session:
        upload = session.get(Upload, upload_id)
        if upload is None:
            raise PirqaInputError("the job's upload was deleted; upload the cloud again and "
                                  "submit a new job", source="upload_id")
        if upload.state != "committed":
            raise PirqaInputError(f"the job's upload is {upload.state}, not committed; commit "
                                  "it before projecting", source="upload_id")
        structure = session.get(Structure, structure_id)
        if structure is None:
            raise PirqaInputError("the job's structure was deleted; create it again and submit "
                                  "a new job", source="structure_id")
        site = session.get(Site, structure.site_id)
        team = session.get(Team, upload.team_id)
        index = survey_index(session, upload_id=upload.id)
        return JobInput(upload_key=upload.object_key, upload_filename=upload.filename,
                        footprint=dict(structure.footprint),
                        expected_height_m=structure.expected_height_m,
                        crs=site.crs if site is not None else None,
                        team_max_points=team.quota_job_points if team else None,
                        index_key=index[1].object_key if index and index[1] else None)


@dataclass(frozen=True)
class UploadInput:
    """The committed upload an ``index`` job reads: plain values, no session."""

    key: str
    filename: str
    team_max_points: int | None = None


def load_upload(upload_id: str | None) -> UploadInput:
    """Read the committed upload of an ``index`` job (it must still exist)."""
    from pirqa.db import Team, Upload

    if not upload_id:
        raise PirqaInputError("the job needs an upload_id (a committed survey upload)",
                              source="upload_id")
    with db_session() as session:
        upload = session.get(Upload, upload_id)
        if upload is None or upload.state != "committed":
            state = "deleted" if upload is None or upload.state == "aborted" else upload.state
            raise PirqaInputError(f"the job's upload is {state}, not committed; upload the "
                                  "survey again and submit a new job", source="upload_id")
        team = session.get(Team, upload.team_id)
        return UploadInput(key=upload.object_key, filename=upload.filename,
                           team_max_points=team.quota_job_points if team else None)


def upload_gone(filename: str) -> PirqaInputError:
    """The error of a job whose upload's object is no longer in the store."""
    return PirqaInputError("the uploaded cloud is no longer in the object store; upload it "
                           "again and submit a new job", source=filename)


def _suffix(filename: str) -> str:
    name = filename.lower()
    for ext in (".laz", ".las", ".ply", ".xyzrgb", ".xyz", ".txt"):
        if name.endswith(ext):
            return ext
    return Path(name).suffix or ".bin"


def points_budget(installation: int, team: int | None) -> int:
    """The points a job may read: the installation's budget, lowered by the team's quota."""
    return installation if team is None else min(installation, team)


def fetch_cloud(ctx: JobContext, job: JobInput, *, downloaded: float, read: float,
                bounds: tuple[float, float, float, float] | None = None) -> PointCloud:
    """Stages ``download`` and ``read``: the job's committed upload as a PointCloud.

    With ``bounds``, an upload indexed by an ``index`` job, or one that is COPC itself
    (``pirqa index``), is not downloaded: only the octree nodes that meet the bounds are
    fetched, by range requests on the object store. The job's ``result.input`` says which
    and how many bytes were read. Errors name the uploaded file, never the worker's
    temporary path; the local copy is deleted as soon as it is read (a cloud can be tens of
    GB).
    """
    from pirqa.io import read_cloud
    from pirqa.storage import ObjectNotFoundError

    if bounds is not None:
        cloud = _fetch_copc_bounds(ctx, job, bounds, read=read)
        if cloud is not None:
            return cloud

    with ctx.stage("download", until=downloaded):
        try:
            path = ctx.download(job.upload_key, "cloud" + _suffix(job.upload_filename))
        except ObjectNotFoundError:
            raise upload_gone(job.upload_filename) from None
    with ctx.stage("read", until=read):
        try:
            cloud = read_cloud(path, max_points=points_budget(ctx.settings.max_job_points,
                                                              job.team_max_points))
        except PirqaInputError as exc:
            raise type(exc)(exc.message, source=job.upload_filename) from None
        ctx.count_points(len(cloud))
        size = path.stat().st_size
        path.unlink(missing_ok=True)
    record_result(ctx.job.id, {"input": {"read": "whole upload", "bytes_read": size,
                                         "object_bytes": size}})
    return cloud


def _fetch_copc_bounds(ctx: JobContext, job: JobInput, bounds, *,
                       read: float) -> PointCloud | None:
    """The points inside ``bounds`` of the upload's COPC index, or of a COPC upload, by range
    requests; None if there is neither (then the upload is downloaded whole)."""
    import io
    import logging

    from pirqa import metrics
    from pirqa.io.copc import COPC_HEAD_BYTES, is_copc_head, read_copc
    from pirqa.storage import ObjectNotFoundError, RangedObject

    ranged, what, name = None, "copc upload", job.upload_filename
    if job.index_key is not None:
        try:
            ranged = RangedObject(ctx.store, job.index_key)
            what, name = "copc index", f"the COPC index of {job.upload_filename}"
        except ObjectNotFoundError:  # deleted behind the row: the upload is still there
            logging.getLogger("pirqa.worker").warning(
                "job %s: the index %s is gone; reading the upload", ctx.job.id, job.index_key)
    if ranged is None:
        try:
            if not is_copc_head(ctx.store.get_range(job.upload_key, 0, COPC_HEAD_BYTES)):
                return None
            ranged = RangedObject(ctx.store, job.upload_key)
        except ObjectNotFoundError:
            raise upload_gone(job.upload_filename) from None
    with ctx.stage("read", until=read):
        cloud = read_copc(io.BufferedReader(ranged, buffer_size=1 << 14), bounds,
                          max_points=points_budget(ctx.settings.max_job_points,
                                                   job.team_max_points),
                          name=name)
        ctx.count_points(len(cloud))
    metrics.BYTES_MOVED.labels("download").inc(ranged.bytes_read)
    record_result(ctx.job.id, {"input": {"read": what, "bytes_read": ranged.bytes_read,
                                         "requests": ranged.requests,
                                         "object_bytes": ranged.size}})
    return cloud


def guide_in_metres(guide_height: Any, job: JobInput, expected_height_m: float | None) -> Any:
    """The job's guide: its own ``guide_height``, else the structure's expected height, else
    the footprint's ``expected_height_m`` property (``expected_height_m``); None: none given."""
    from pirqa.mcop.project import parse_guide

    if guide_height is not None:
        return parse_guide(guide_height)
    return job.expected_height_m if job.expected_height_m is not None else expected_height_m
