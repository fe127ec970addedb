"""The ``complete`` job (queue ``inference``): project, inpaint, reproject, mesh, store.

Thin, like every task here: ids in, one library call (:func:`pirqa.complete.complete_structure`),
artifacts out under ``teams/<team>/jobs/<job>/``. The model is the job's own version if it
names one, else the team's active version, else the institution's shared active version,
else the tiny model shipped with Pirqa; each pool process keeps the models it has loaded
(keyed by version, so promoting a new version makes the next job load it). The model used
is recorded in the job (``result.model_ref``, ``model_version_id``) and in report.json.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass
from typing import Any

from pirqa.errors import PirqaInputError
from pirqa.queue import JobContext, db_session, job_task
from services.inferencer.runtime import cached_model, device
from services.projector.tasks import fetch_cloud, load_input

PARAMS = {"guide", "pixel_size", "height_px", "tile", "mesh", "mesh_depth", "crop_buffer_m"}
_KEEP_MODELS = 2


@dataclass(frozen=True)
class ModelChoice:
    key: str  # cache key: the version id, or "shipped"
    name: str
    checkpoint_key: str | None  # object-store key; None for the shipped model
    ref: str = ""  # the trace: the version id, or shipped:<sha256 prefix>
    version_id: str | None = None


def completion_params(params: dict[str, Any]) -> dict[str, Any]:
    """Validate a completion job's params; raise PirqaInputError naming the bad one."""
    from pirqa.mcop.project import parse_guide

    unknown = sorted(set(params) - PARAMS)
    if unknown:
        raise PirqaInputError(f"unknown parameter(s) {', '.join(unknown)} for a completion; "
                              f"use {', '.join(sorted(PARAMS))}", source="params")

    def number(name, default, lo, hi, kind=float):
        value = params.get(name, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or not lo <= value <= hi:
            raise PirqaInputError(f"must be a number between {lo} and {hi}, got {value!r}",
                                  source=f"params.{name}")
        return kind(value)

    mesh = params.get("mesh", True)
    if not isinstance(mesh, bool):
        raise PirqaInputError("must be true or false", source="params.mesh")
    return {"guide": parse_guide(params.get("guide")),
            "pixel_size": number("pixel_size", 0.02, 0.002, 0.5),
            "height_px": number("height_px", None, 32, 4096, int),
            "tile": number("tile", 1024, 64, 1 << 20, int),
            "mesh": mesh, "mesh_depth": number("mesh_depth", 9, 5, 11, int),
            "crop_buffer_m": number("crop_buffer_m", 1.5, 0.0, 50.0)}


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
    return ModelChoice("shipped", "pirqa-tiny-synth (shipped)", None,
                       ref=versions.model_ref(None, shipped_path=default_model_path()))


def record_trace(job_id: str, choice: ModelChoice) -> None:
    """Write the model the completion used into the job: ``result.model_ref`` and, for an
    unpinned job that used a version, ``model_version_id``."""
    from pirqa.db import Job

    with db_session() as session:
        job = session.get(Job, job_id)
        if job is None:
            return
        job.result = {**(job.result or {}), "model_ref": choice.ref, "model": choice.name}
        if job.model_version_id is None and choice.version_id is not None:
            job.model_version_id = choice.version_id
        session.commit()


def load_model(ctx: JobContext, choice: ModelChoice):
    """The generator for ``choice``, from this process's cache or the object store."""
    from pirqa.complete import default_model_path
    from pirqa.model import load_generator
    from services.inferencer import runtime

    def load(dev):
        if choice.checkpoint_key is None:
            return load_generator(default_model_path(), map_location=dev)
        path = ctx.download(choice.checkpoint_key, "model.pt")
        try:
            return load_generator(path, map_location=dev)
        finally:
            path.unlink(missing_ok=True)

    generator = cached_model(f"generator:{choice.key}", load)
    models = runtime._state.get("models", {})
    while len(models) > _KEEP_MODELS:  # drop the oldest versions (insertion order)
        models.pop(next(iter(models)))
    return generator.to(device())


@job_task("pirqa.inference.complete")
def complete(ctx: JobContext) -> None:
    """Restore one structure and store its clouds, mesh, MCOP files and pictures."""
    from pirqa.complete import ARTIFACTS, complete_structure, write_artifacts
    from pirqa.mcop import parse_footprint

    params = completion_params(ctx.job.params)
    job = load_input(ctx.job.id, ctx.job.upload_id, ctx.job.structure_id)
    footprint = parse_footprint(job.footprint, source="structure footprint")
    with ctx.stage("model", until=0.05):
        choice = choose_model(ctx.job.team_id, ctx.job.model_version_id)
        generator = load_model(ctx, choice)
    cloud = fetch_cloud(ctx, job, downloaded=0.12, read=0.2)
    guide = params["guide"] if params["guide"] is not None else job.expected_height_m
    with ctx.stage("complete", until=0.85) as stage:
        result = complete_structure(
            cloud, footprint, generator, guide=guide, pixel_size=params["pixel_size"],
            height_px=params["height_px"], crop_buffer=params["crop_buffer_m"],
            tile=params["tile"], device=str(device()), mesh=params["mesh"],
            mesh_depth=params["mesh_depth"],
            progress=lambda name, fraction: stage.progress(fraction))
    with ctx.stage("store", until=1.0):
        out = ctx.workdir / "out"
        paths = write_artifacts(result, out, model=choice.name, model_ref=choice.ref)
        for i, (name, p) in enumerate(sorted(paths.items()), start=1):
            ctype = ARTIFACTS.get(name, "image/png" if name.endswith(".png") else
                                  "application/octet-stream")
            ctx.store_artifact(name.replace("/", "-"), p, ctype)
            ctx.progress(i / len(paths))
        shutil.rmtree(out, ignore_errors=True)
        record_trace(ctx.job.id, choice)
