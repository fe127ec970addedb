"""The ``complete`` job (queue ``inference``): project, inpaint, reproject, mesh, store.

Thin, like every task here: ids in, one library call (:func:`pirqa.complete.complete_structure`),
artifacts out under ``teams/<team>/jobs/<job>/``. The model is the job's own version if it
names one, else the team's active version, else the institution's shared active version,
else the tiny model shipped with Pirqa. With site adaptation on, the weights the last
completion of the same site adapted are a second start: the adaptation begins from
whichever does better on the structure's held-out columns. Each pool process keeps the
models it has loaded (keyed by version, so promoting a new version makes the next job load
it). The model used is recorded in the job (``result.model_ref``, ``model_version_id``)
and in report.json.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pirqa.errors import PirqaInputError
from pirqa.params import CompleteParams, parse_params
from pirqa.queue.app import db_session
from pirqa.queue.task import JobContext, job_task
from pirqa.worker.inputs import fetch_cloud, guide_in_metres, load_input
from pirqa.worker.results import record_result
from pirqa.worker.runtime import cached_model, device

_KEEP_MODELS = 2


@dataclass(frozen=True)
class ModelChoice:
    key: str  # cache key: the version id, or "shipped"
    name: str
    checkpoint_key: str | None  # object-store key; None for the shipped model
    ref: str = ""  # the trace: the version id, or shipped:<sha256 prefix>
    version_id: str | None = None


def choose_model(team_id: str, version_id: str | None) -> ModelChoice:
    """The model a completion for ``team_id`` uses (see the module docstring)."""
    from pirqa import versions
    from pirqa.complete import default_model_path
    from pirqa.db import ModelVersion

    with db_session() as session:
        if version_id is not None:
            v = session.get(ModelVersion, version_id)
            if v is None or v.team_id not in (team_id, None) or not v.checkpoint_key:
                raise PirqaInputError("the job's model version is gone or has no checkpoint; "
                                      "submit again without model_version_id",
                                      source="model_version_id")
        else:
            v = versions.active(session, team_id=team_id)
        if v is not None:
            return ModelChoice(v.id, v.name, v.checkpoint_key, ref=v.id, version_id=v.id)
    return ModelChoice("shipped", "pirqa-tiny-course (shipped)", None,
                       ref=versions.model_ref(None, shipped_path=default_model_path()))


def site_start(team_id: str, structure_id: str | None, job_id: str,
               choice: ModelChoice | None) -> ModelChoice | None:
    """The weights an earlier completion adapted to a structure of this job's site (the
    newest such candidate of the team), unless it is the model already chosen."""
    from pirqa import versions
    from pirqa.db import Structure

    if not structure_id:
        return None
    with db_session() as session:
        structure = session.get(Structure, structure_id)
        if structure is None:
            return None
        v = versions.site_adapted(session, team_id=team_id, site_id=structure.site_id,
                                  exclude_job=job_id)
        if v is None or (choice is not None and v.id == choice.version_id):
            return None
        return ModelChoice(v.id, v.name, v.checkpoint_key, ref=v.id, version_id=v.id)


def record_trace(job_id: str, choice: ModelChoice) -> None:
    """Write the model the completion used into the job: ``result.model_ref`` and, for an
    unpinned job that used a version, ``model_version_id``."""
    record_result(job_id, {"model_ref": choice.ref, "model": choice.name},
                  version_id=choice.version_id)


def outcome(stats: dict[str, Any]) -> dict[str, Any]:
    """What a completion puts in its job's result besides the model."""
    keys = ("method", "observed_share", "min_observed", "image_size", "adaptation",
            "points_observed", "points_synthesised")
    return {k: stats[k] for k in keys if k in stats}


def load_model(ctx: JobContext, choice: ModelChoice):
    """The generator for ``choice``, from this process's cache or the object store."""
    from pirqa.complete import default_model_path
    from pirqa.model import load_generator

    def load(dev):
        if choice.checkpoint_key is None:
            return load_generator(default_model_path(), map_location=dev)
        path = ctx.download(choice.checkpoint_key, "model.pt")
        try:
            return load_generator(path, map_location=dev)
        finally:
            path.unlink(missing_ok=True)

    generator = cached_model(f"generator:{choice.key}", load, keep=_KEEP_MODELS)
    return generator.to(device())


def store_adapted(ctx: JobContext, result: Any, choice: ModelChoice | None, out: Path) -> Path:
    """Store the site-adapted generator under the team's models and register it as a
    candidate version (source "adaptation"); return the file, kept as an artifact too."""
    from pirqa import versions
    from pirqa.model import save_generator

    data = save_generator(result.adapted)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "adapted-model.pt"
    path.write_bytes(data)
    key = f"teams/{ctx.job.team_id}/models/adapted-{ctx.job.id}/generator.pt"
    ctx.store.put_bytes(key, data, content_type="application/x-pirqa-generator")
    name = f"{choice.name if choice else 'model'} adapted (job {ctx.job.id[:8]})"
    with db_session() as session:
        row = versions.register_adapted(
            session, team_id=ctx.job.team_id, name=name[:200],
            parent_id=choice.version_id if choice else None, job_id=ctx.job.id,
            checkpoint_key=key, checkpoint_sha256=versions.sha256_bytes(data),
            checkpoint_bytes=len(data), adaptation=result.stats.get("adaptation", {}))
        result.stats.setdefault("adaptation", {})["candidate_version_id"] = row.id
    return path


@job_task("pirqa.inference.complete")
def complete(ctx: JobContext) -> None:
    """Restore one structure and store its clouds, mesh, MCOP files and pictures."""
    from pirqa.complete import ARTIFACTS, InsufficientEvidence, complete_structure, write_artifacts
    from pirqa.mcop import parse_footprint
    from pirqa.mcop.footprint import footprint_bounds
    from pirqa.mcop.project import DEFAULT_PIXEL_SIZE
    from pirqa.mcop.units import Lengths, cloud_frame, crs_units

    params: CompleteParams = parse_params("complete", ctx.job.params)
    job = load_input(ctx.job.upload_id, ctx.job.structure_id)
    footprint = parse_footprint(job.footprint, source="structure footprint")
    choice, generator, site, adapt_from = None, None, None, []
    with ctx.stage("model", until=0.05):
        if params.method == "model":
            choice = choose_model(ctx.job.team_id, ctx.job.model_version_id)
            generator = load_model(ctx, choice)
            # the next structure of a site starts from the weights the last one adapted,
            # when they do better on its own held-out columns (a pinned version is kept)
            if params.adapt_minutes > 0 and ctx.job.model_version_id is None:
                site = site_start(ctx.job.team_id, ctx.job.structure_id, ctx.job.id, choice)
                if site is not None:
                    adapt_from = [("site", load_model(ctx, site))]
    # settings are metres; a cloud in feet is completed in feet (its outputs stay in feet).
    # The site's CRS sizes the box a COPC survey is read in, the cloud's own the rest.
    box = crs_units(job.crs, source="site crs").length(params.crop_buffer_m)
    cloud = fetch_cloud(ctx, job, downloaded=0.12, read=0.2,
                        bounds=footprint_bounds(footprint, box))
    frame = cloud_frame(cloud.crs or job.crs, footprint, Lengths(
        pixel_size=params.pixel_size, crop_buffer=params.crop_buffer_m,
        guide=guide_in_metres(params.guide_height, job, footprint.expected_height_m)),
        source=job.upload_filename, default_pixel_size=DEFAULT_PIXEL_SIZE)
    lengths = frame.lengths
    with ctx.stage("complete", until=0.85) as stage:
        try:
            result = complete_structure(
                cloud, frame.footprint, generator, method=params.method, guide=lengths.guide,
                pixel_size=lengths.pixel_size, height_px=params.height_px,
                min_observed=params.min_observed, adapt_minutes=params.adapt_minutes,
                adapt_from=adapt_from, crop_buffer=lengths.crop_buffer,
                camera_distance=lengths.camera_distance, corner_radius=lengths.corner_radius,
                end_extension=lengths.end_extension, observed_cell=lengths.observed_cell,
                units=frame.units, tile=params.tile,
                device=str(device()), mesh=params.mesh, mesh_depth=params.mesh_depth,
                progress=lambda name, fraction: stage.progress(fraction))
        except InsufficientEvidence as exc:  # the job fails with its message; keep the share
            record_result(ctx.job.id, {"method": params.method,
                                       "observed_share": round(exc.share, 4),
                                       "min_observed": exc.minimum,
                                       "image_size": exc.image_size})
            raise
    if site is not None and result.stats.get("adaptation", {}).get("start") == "site":
        choice = site  # the completion began from the site's weights: the trace names them
    with ctx.stage("store", until=1.0):
        out = ctx.workdir / "out"
        adapted = store_adapted(ctx, result, choice, out) if result.adapted is not None \
            else None
        paths = write_artifacts(result, out, model=choice.name if choice else "",
                                model_ref=choice.ref if choice else "")
        if adapted is not None:
            paths["adapted-model.pt"] = adapted
        for i, (name, p) in enumerate(sorted(paths.items()), start=1):
            ctype = ARTIFACTS.get(name, "image/png" if name.endswith(".png") else
                                  "application/octet-stream")
            ctx.store_artifact(name.replace("/", "-"), p, ctype)
            ctx.progress(i / len(paths))
        shutil.rmtree(out, ignore_errors=True)
        if choice is not None:
            record_trace(ctx.job.id, choice)
        record_result(ctx.job.id, outcome(result.stats))
