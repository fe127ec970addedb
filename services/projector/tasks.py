"""Projection tasks: the committed upload's cloud and the structure's footprint -> MCOP.

The task is thin (STYLE.md rule 4): it reads ids from the job, fetches the cloud through the
object store, calls the MCOP library and stores the outputs under the job's prefix
(``teams/<team>/jobs/<job>/``), so a re-run overwrites the same keys.
"""

from __future__ import annotations

from celery import Task

from pirqa.params import ProjectParams, parse_params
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
        source=job.upload_filename)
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
