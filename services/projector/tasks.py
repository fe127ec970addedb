"""Projection tasks: the committed upload's cloud and the structure's footprint -> MCOP.

The task is thin (STYLE.md rule 4): it reads ids from the job, fetches the cloud through the
object store, calls the MCOP library and stores the outputs under the job's prefix
(``teams/<team>/jobs/<job>/``), so a re-run overwrites the same keys.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pirqa.errors import PirqaInputError
from pirqa.queue import JobContext, db_session, job_task

MCOP_NAME = "mcop.npz"
MCOP_TYPE = "application/x-pirqa-mcop+npz"
PREVIEW_TYPE = "image/png"

# job params a client may give, with their defaults and allowed range
PARAMS: dict[str, tuple[float | None, float, float]] = {
    "pixel_size": (0.02, 0.002, 0.5),
    "height_px": (None, 32, 4096),
    "camera_distance": (0.25, 0.01, 5.0),
    "crop_buffer_m": (1.5, 0.0, 50.0),
    "guide_height": (None, 0.05, 100.0),
}


@dataclass(frozen=True)
class ProjectionInput:
    """The rows a projection needs, read once: plain values, no session attached."""

    upload_key: str
    upload_filename: str
    footprint: dict[str, Any]
    expected_height_m: float | None
    crs: str | None
    team_max_points: int | None = None  # the team's quota_job_points


def projection_params(params: dict[str, Any]) -> dict[str, Any]:
    """Validate the job's params and fill in defaults; raise PirqaInputError naming the bad one."""
    unknown = sorted(set(params) - set(PARAMS))
    if unknown:
        raise PirqaInputError(f"unknown parameter(s) {', '.join(unknown)} for a projection; "
                              f"use {', '.join(PARAMS)}", source="params")
    out: dict[str, Any] = {}
    for name, (default, lo, hi) in PARAMS.items():
        value = params.get(name, default)
        if value is None:
            out[name] = None
            continue
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise PirqaInputError(f"must be a number, got {value!r}", source=f"params.{name}")
        if not lo <= value <= hi:
            raise PirqaInputError(f"must be between {lo} and {hi}, got {value}",
                                  source=f"params.{name}")
        out[name] = int(value) if name == "height_px" else float(value)
    return out


def load_input(job_id: str, upload_id: str | None, structure_id: str | None) -> ProjectionInput:
    """Read the upload and structure of a projection job (both must still exist)."""
    from pirqa.db import Site, Structure, Team, Upload

    if not upload_id:
        raise PirqaInputError("a projection job needs an upload_id (a committed cloud upload)",
                              source="upload_id")
    if not structure_id:
        raise PirqaInputError("a projection job needs a structure_id (the footprint to "
                              "project)", source="structure_id")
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
        return ProjectionInput(upload_key=upload.object_key, upload_filename=upload.filename,
                               footprint=dict(structure.footprint),
                               expected_height_m=structure.expected_height_m,
                               crs=site.crs if site is not None else None,
                               team_max_points=team.quota_job_points if team else None)


def _suffix(filename: str) -> str:
    name = filename.lower()
    for ext in (".laz", ".las", ".ply", ".xyzrgb", ".xyz", ".txt"):
        if name.endswith(ext):
            return ext
    return Path(name).suffix or ".bin"


def points_budget(installation: int, team: int | None) -> int:
    """The points a job may read: the installation's budget, lowered by the team's quota."""
    return installation if team is None else min(installation, team)


def fetch_cloud(ctx: JobContext, job: ProjectionInput, *, downloaded: float, read: float):
    """Stages ``download`` and ``read``: the job's committed upload as a PointCloud.

    Errors name the uploaded file, never the worker's temporary path; the local copy is
    deleted as soon as it is read (a cloud can be tens of GB).
    """
    from pirqa.io import read_cloud
    from pirqa.storage import ObjectNotFoundError

    with ctx.stage("download", until=downloaded):
        try:
            path = ctx.download(job.upload_key, "cloud" + _suffix(job.upload_filename))
        except ObjectNotFoundError:
            raise PirqaInputError("the uploaded cloud is no longer in the object store; upload "
                                  "it again and submit a new job",
                                  source=job.upload_filename) from None
    with ctx.stage("read", until=read):
        try:
            cloud = read_cloud(path, max_points=points_budget(ctx.settings.max_job_points,
                                                              job.team_max_points))
        except PirqaInputError as exc:
            raise type(exc)(exc.message, source=job.upload_filename) from None
        ctx.count_points(len(cloud))
        path.unlink(missing_ok=True)
    return cloud


@job_task("pirqa.projection.project")
def project(ctx: JobContext) -> None:
    """Download the cloud, crop the structure, project it to MCOP, store file and previews."""
    from pirqa.mcop import crop_to_footprint, parse_footprint, project_cloud, save_mcop
    from pirqa.mcop.preview import write_previews

    params = projection_params(ctx.job.params)
    job = load_input(ctx.job.id, ctx.job.upload_id, ctx.job.structure_id)
    footprint = parse_footprint(job.footprint, source="structure footprint")

    cloud = fetch_cloud(ctx, job, downloaded=0.15, read=0.35)
    with ctx.stage("crop", until=0.45):
        cloud = crop_to_footprint(cloud, footprint, buffer_m=params["crop_buffer_m"])
    with ctx.stage("project", until=0.8):
        guide = params["guide_height"] or job.expected_height_m
        image = project_cloud(cloud, footprint, pixel_size=params["pixel_size"],
                              height_px=params["height_px"], guide=guide,
                              camera_distance=params["camera_distance"])
    with ctx.stage("previews", until=0.9):
        mcop_path = ctx.workdir / MCOP_NAME
        save_mcop(mcop_path, image)
        previews = write_previews(image, ctx.workdir / "previews", prefix="preview-")
    with ctx.stage("store", until=1.0):
        ctx.store_artifact(MCOP_NAME, mcop_path, MCOP_TYPE)
        for i, preview in enumerate(previews, start=1):
            ctx.store_artifact(preview.name, preview, PREVIEW_TYPE)
            ctx.progress(i / len(previews))
