"""Projection tasks: the committed upload's cloud and the structure's footprint -> MCOP.

The task is thin (STYLE.md rule 4): it reads ids from the job, fetches the cloud through the
object store, calls the MCOP library and stores the outputs under the job's prefix
(``teams/<team>/jobs/<job>/``), so a re-run overwrites the same keys.
"""

from __future__ import annotations

from celery import Task

from pirqa.errors import PirqaInputError
from pirqa.params import IndexParams, ProjectParams, parse_params
from pirqa.queue.app import PREVIEW_TASK, app, current_settings, db_session, open_store
from pirqa.queue.task import JobContext, backoff_s, is_transient, job_task
from pirqa.worker.inputs import fetch_cloud, guide_in_metres, load_input

MCOP_NAME = "mcop.npz"
MCOP_TYPE = "application/x-pirqa-mcop+npz"
PREVIEW_TYPE = "image/png"


@job_task("pirqa.projection.project")
def project(ctx: JobContext) -> None:
    """Download the cloud, crop the structure, project it to MCOP, store file and previews."""
    from pirqa.mcop import crop_to_footprint, parse_footprint, project_cloud, save_mcop
    from pirqa.mcop.footprint import footprint_bounds
    from pirqa.mcop.preview import write_previews
    from pirqa.mcop.project import DEFAULT_PIXEL_SIZE
    from pirqa.mcop.units import Lengths, cloud_frame, crs_units

    params: ProjectParams = parse_params("project", ctx.job.params)
    job = load_input(ctx.job.upload_id, ctx.job.structure_id)
    footprint = parse_footprint(job.footprint, source="structure footprint")

    # settings are metres; a cloud in feet is projected in feet (and its outputs stay in
    # feet). The site's CRS sizes the box a COPC survey is read in, the cloud's own the rest.
    box = crs_units(job.crs, source="site crs").length(params.crop_buffer_m)
    cloud = fetch_cloud(ctx, job, downloaded=0.15, read=0.35,
                        bounds=footprint_bounds(footprint, box))
    frame = cloud_frame(cloud.crs or job.crs, footprint, Lengths(
        pixel_size=params.pixel_size, crop_buffer=params.crop_buffer_m,
        camera_distance=params.camera_distance,
        guide=guide_in_metres(params.guide_height, job, footprint.expected_height_m)),
        source=job.upload_filename, default_pixel_size=DEFAULT_PIXEL_SIZE)
    footprint, lengths = frame.footprint, frame.lengths
    with ctx.stage("crop", until=0.45):
        cloud = crop_to_footprint(cloud, footprint, buffer_m=lengths.crop_buffer)
    with ctx.stage("project", until=0.8):
        image = project_cloud(cloud, footprint, pixel_size=lengths.pixel_size,
                              height_px=params.height_px, guide=lengths.guide,
                              camera_distance=lengths.camera_distance,
                              corner_radius=lengths.corner_radius,
                              end_extension=lengths.end_extension, units=frame.units)
    with ctx.stage("previews", until=0.9):
        mcop_path = ctx.workdir / MCOP_NAME
        save_mcop(mcop_path, image)
        previews = write_previews(image, ctx.workdir / "previews", prefix="preview-")
    with ctx.stage("store", until=1.0):
        ctx.store_artifact(MCOP_NAME, mcop_path, MCOP_TYPE)
        for i, preview in enumerate(previews, start=1):
            ctx.store_artifact(preview.name, preview, PREVIEW_TYPE)
            ctx.progress(i / len(previews))


@job_task("pirqa.projection.index")
def index(ctx: JobContext) -> None:
    """Index the committed LAS/LAZ survey into COPC once (the artifact survey.copc.laz):
    every structure job of the upload then reads only its bounds, by range requests. A
    survey that is COPC already is checked, not copied."""
    import io

    from pirqa.io.copc import COPC_HEAD_BYTES, check_copc, index_copc, is_copc_head
    from pirqa.jobs import INDEX_ARTIFACT, INDEX_CONTENT_TYPE
    from pirqa.storage import ObjectNotFoundError, RangedObject
    from pirqa.worker.inputs import load_upload, points_budget, upload_gone
    from pirqa.worker.results import record_result

    params: IndexParams = parse_params("index", ctx.job.params)
    upload = load_upload(ctx.job.upload_id)
    with ctx.stage("download", until=0.3):
        try:
            head = ctx.store.get_range(upload.key, 0, COPC_HEAD_BYTES)
            if is_copc_head(head):
                ranged = RangedObject(ctx.store, upload.key)
                summary = check_copc(io.BufferedReader(ranged, buffer_size=1 << 14),
                                     name=upload.filename)
                record_result(ctx.job.id, {"copc": "upload", **summary,
                                           "bytes": ranged.size})
                return
            if head[:4] != b"LASF":
                raise PirqaInputError("a survey is indexed from a LAS or LAZ file, and this "
                                      "one is not (it does not start with 'LASF'); convert "
                                      "it to LAZ and upload it again", source=upload.filename)
            path = ctx.download(upload.key, "survey.laz")
        except ObjectNotFoundError:
            raise upload_gone(upload.filename) from None
    budget = points_budget(ctx.settings.max_index_points, upload.team_max_points)
    _check_index_budget(path, upload.filename, budget)
    target = ctx.workdir / INDEX_ARTIFACT
    with ctx.stage("index", until=0.9) as stage:
        shown = [0.0]

        def progress(step: str, fraction: float) -> None:  # spill, then octree
            done = fraction / 2 + (0.5 if step == "octree" else 0.0)
            if done - shown[0] >= 0.02:  # each report is a database write
                shown[0] = done
                stage.progress(done)

        try:
            report = index_copc(path, target, node_points=params.node_points,
                                max_points=budget, progress=progress)
        except PirqaInputError as exc:  # named by the user's file, not the worker's copy
            raise type(exc)(exc.message, source=upload.filename) from None
        finally:
            path.unlink(missing_ok=True)
        ctx.count_points(report["points"])
    with ctx.stage("store", until=1.0):
        ctx.store_artifact(INDEX_ARTIFACT, target, INDEX_CONTENT_TYPE)
    record_result(ctx.job.id, {"copc": "artifact", "bytes": target.stat().st_size,
                               **{k: report[k] for k in ("points", "nodes", "levels",
                                                         "bounds")}})


def _check_index_budget(path, filename: str, budget: int) -> None:
    """Refuse a survey whose header declares more points than an index job may write (what
    the header cannot tell, index_copc reports in its own words)."""
    from pirqa.io.copc import declared_points

    n = declared_points(path)
    if n is not None and n > budget:
        raise PirqaInputError(f"the survey holds {n:,} points, more than the {budget:,} an "
                              "index job may write; split it into parts, or ask an operator "
                              "to raise the limit (PIRQA_MAX_INDEX_POINTS, or the team's "
                              "quota_job_points)", source=filename)


@app.task(name=PREVIEW_TASK, bind=True, ignore_result=True, max_retries=6)
def preview(self: Task, upload_id: str) -> None:
    """Render the committed upload's top-down view (the app draws footprints on it)."""
    from pirqa.worker.preview import render_upload_preview

    settings = current_settings()
    try:
        render_upload_preview(db_session, open_store(settings), upload_id,
                              max_px=settings.preview_max_px)
    except Exception as exc:
        if is_transient(exc) and self.request.retries < self.max_retries:
            raise self.retry(exc=exc, countdown=backoff_s(self.request.retries)) from None
        raise
