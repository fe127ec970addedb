"""Training tasks (queue ``training``) and the beat entry that schedules them.

``pirqa.training.train`` is a thin job task (STYLE.md rule 4): ids and params in, the team's
MCOP images from the object store, one call of :func:`pirqa.train.train`, the version recorded.
Its stages:

1. ``data``: the model version of this job is found (a re-delivered job) or created in
   ``training`` with its data manifest frozen in it (the images, their checksums, the split),
   so every attempt trains on the same images. It starts from ``init_from``: by default
   (``active``) what the scope's completions use now, its active version or else the shipped
   model (recorded as ``manifest["init_from"]``, ``shipped:<sha256 prefix>``).
2. ``patchbank``: the scope's patch bank is read from the object store, grown with the images it
   does not hold yet and written back.
3. ``train``: in this process, or on ``PIRQA_TRAIN_PROCESSES`` ranks through torchrun
   (:mod:`services.trainer.distributed`). Checkpoints go to ``teams/<team>/models/<version>/``
   (``shared/models/<version>/`` for the institution's model) through
   :class:`StoreCheckpoints`; a job whose worker was killed is delivered again (``acks_late``
   on worker loss, or the reconciler once its heartbeat stops) and resumes from ``last.pt`` at
   the step it reached. Progress is step / steps.
4. ``evaluate``: the candidate, the scope's active version, the shipped model and OpenCV Telea
   complete the same held-out cases (:func:`evaluate_candidate`, :mod:`pirqa.evaluation.gate`).
5. ``record``: metrics, the gate's decision and its numbers go into the version; it becomes
   ``active`` (the scope's previous active version retires) only if the gate promotes it.

Like the inferencer, the trainer holds a GPU per worker process and initialises it lazily in
the pool child (:mod:`pirqa.worker.runtime`): no torch import at module level.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

from pirqa.errors import PirqaInputError
from pirqa.params import TrainParams, parse_params
from pirqa.queue.app import TRAIN_SCHEDULE_TASK, app, current_settings, db_session
from pirqa.queue.task import JobContext, job_task
from pirqa.worker.runtime import device_info
from services.trainer.training import (
    BANK_CONTENT_TYPE,
    ImageSource,
    StoreCheckpoints,
    bank_key,
    manifest_digest,
    scheduled_job_params,
    split_columns,
    update_bank,
)

log = logging.getLogger("pirqa.trainer")

TRAIN_TASK = "pirqa.training.train"
SCHEDULE_TASK = TRAIN_SCHEDULE_TASK
GENERATOR_FILE = "generator.pt"
SHIPPED_GENERATOR = "tiny-course"  # the configuration of the model shipped with Pirqa


@app.task(name="pirqa.training.device", bind=True, ignore_result=False, acks_late=False)
def device(self: Any) -> dict[str, Any]:
    """Report the device this worker's child trains on (initialises it lazily)."""
    return device_info()


def torch_device() -> Any:
    """The device this trainer trains on: ``PIRQA_TRAIN_DEVICE``, else the worker's default
    (the first visible GPU, else the CPU)."""
    import torch

    from pirqa.worker.runtime import device

    configured = current_settings().train_device
    if not configured:
        return device()
    if configured.startswith("cuda") and not torch.cuda.is_available():
        raise PirqaInputError("this trainer has no GPU; set PIRQA_TRAIN_DEVICE=cpu or run the "
                              "GPU trainer", source="PIRQA_TRAIN_DEVICE")
    return torch.device(configured)


# ---------------------------------------------------------------------------------------------
# the version of a job, and its scope


@dataclass(frozen=True)
class VersionInfo:
    """The rows a training needs, read once: plain values, no session attached."""

    id: str
    owner: str | None  # team id, or None for the institution's model
    name: str
    parent_id: str | None
    parent_key: str | None
    manifest: dict[str, Any]
    metrics: dict[str, Any]
    state: str
    parent_sha256: str | None = None
    active_id: str | None = None  # what the scope's completions use now: the gate's reference
    active_key: str | None = None

    @property
    def prefix(self) -> str:
        scope = "shared/" if self.owner is None else f"teams/{self.owner}/"
        return f"{scope}models/{self.id}/"


def _scope_teams(job_team: str, params: TrainParams) -> tuple[str | None, list[str]]:
    """(owner of the version, teams whose images it trains on)."""
    if params.scope == "team":
        return job_team, [job_team]
    shared = list(current_settings().train_shared_teams)
    if job_team not in shared:
        raise PirqaInputError("this team has not opted in to the institution's shared model "
                              "(PIRQA_TRAIN_SHARED_TEAMS); train with scope 'team'",
                              source="params.scope")
    return None, shared


SHIPPED = "shipped"  # init_from: the model shipped with Pirqa (what completions use by default)


def _choose_parent(session: Any, owner: str | None, params: TrainParams) -> Any:
    """The version to fine-tune from, :data:`SHIPPED` for the shipped model, or None (from
    scratch). ``active`` is what the scope's completions use now: its active version, else
    the shipped model, so a team's first training starts from the model it already has."""
    from pirqa import versions
    from pirqa.db import ModelVersion

    if params.init_from == "none":
        return None
    if params.init_from == SHIPPED:  # TrainParams refuses it with another generator
        return SHIPPED
    if params.init_from != "active":
        parent = session.get(ModelVersion, params.init_from)
        if parent is None or parent.team_id not in (owner, None) or not parent.checkpoint_key:
            raise PirqaInputError("the model version to fine-tune from is not this team's or "
                                  "has no checkpoint", source="params.init_from")
        return parent
    parent = versions.active(session, team_id=owner)
    if parent is None:  # the scope's completions use the shipped model
        return SHIPPED if params.generator in (None, SHIPPED_GENERATOR) else None
    if params.generator is not None and parent.name != f"pirqa-{params.generator}":
        return None  # another architecture: train from scratch (the gate still compares)
    return parent


def _shipped_bytes(ref: str) -> bytes:
    """The shipped model's checkpoint, if it is still the file ``ref`` names (a re-delivered
    job must not start from another one)."""
    from pirqa import versions
    from pirqa.complete import default_model_path

    data = default_model_path().read_bytes()
    if versions.SHIPPED_PREFIX + versions.sha256_bytes(data)[:16] != ref:
        raise PirqaInputError(f"the shipped model changed since this training started (it was "
                              f"{ref}); submit the training again", source="params.init_from")
    return data


def _resolve_images(session: Any, team_ids: list[str], params: TrainParams
                    ) -> list[ImageSource]:
    from services.trainer.schedule import current_images

    images = current_images(session, team_ids)
    if params.data is not None:
        by_id = {i.id: i for i in images}
        missing = [i for i in params.data if i not in by_id]
        if missing:
            raise PirqaInputError(f"{len(missing)} of the job's images are no longer the newest "
                                  f"projection of a structure of this scope (first: "
                                  f"{missing[0]}); submit the training again",
                                  source="params.data")
        images = [by_id[i] for i in sorted(set(params.data))]
    if not images:
        raise PirqaInputError("the team has no succeeded projection to train on; project its "
                              "structures first", source="images")
    return images


def prepare_version(ctx: JobContext, params: TrainParams) -> VersionInfo:
    """This job's model version: found (a re-delivery, or a retried job) or created in
    ``training`` with the frozen manifest (:mod:`pirqa.versions`)."""
    from pirqa import versions
    from pirqa.db import ModelVersion
    from pirqa.model import GENERATOR_CONFIGS

    owner, team_ids = _scope_teams(ctx.job.team_id, params)
    with db_session() as session:
        row = versions.for_job(session, ctx.job.id)
        if row is None:
            parent = _choose_parent(session, owner, params)
            shipped = parent == SHIPPED
            generator = params.generator
            if generator is None and shipped:
                generator = SHIPPED_GENERATOR
            elif generator is None and parent is not None:
                generator = parent.name.removeprefix("pirqa-")
            if generator not in GENERATOR_CONFIGS:
                generator = "tiny"
            if shipped:
                from pirqa.complete import default_model_path

                init_ref: str | None = versions.shipped_ref(default_model_path())
            else:
                init_ref = parent.id if parent is not None else None
            images = _resolve_images(session, team_ids, params)
            manifest = {"images": [i.as_dict() for i in images],
                        "digest": manifest_digest(images), "generator": generator,
                        "held_out": {"fraction": params.held_out,
                                     "split": "last columns of each image"},
                        "scope": params.scope, "source_teams": team_ids,
                        "init_from": init_ref}
            row = versions.start_training(session, owner=owner, name=f"pirqa-{generator}",
                                          parent_id=None if shipped or parent is None
                                          else parent.id,
                                          manifest=manifest, job_id=ctx.job.id)
        else:
            versions.resume_training(session, row)
        parent_key = parent_sha = None
        if row.parent_id is not None:
            parent_row = session.get(ModelVersion, row.parent_id)
            if parent_row is not None:
                parent_key = parent_row.checkpoint_key
                parent_sha = ((parent_row.manifest or {}).get("checkpoint") or {}).get("sha256")
        reference = versions.active(session, team_id=owner)
        return VersionInfo(id=row.id, owner=row.team_id, name=row.name,
                           parent_id=row.parent_id, parent_key=parent_key,
                           manifest=dict(row.manifest or {}), metrics=dict(row.metrics or {}),
                           state=row.state, parent_sha256=parent_sha,
                           active_id=reference.id if reference is not None else None,
                           active_key=reference.checkpoint_key if reference is not None
                           else None)


def _read_model(ctx: JobContext, key: str, *, sha256: str | None, source: str) -> tuple[bytes,
                                                                                       Any]:
    """A model version's checkpoint bytes and generator; an unreadable or altered file is an
    input error naming ``source``, not an internal one."""
    import hashlib

    from pirqa.model import load_generator
    from pirqa.storage import ObjectNotFoundError

    try:
        data = ctx.store.get_bytes(key)
    except ObjectNotFoundError:
        raise PirqaInputError("the checkpoint of the model version is no longer in the object "
                              "store; choose another version or init_from 'none'",
                              source=source) from None
    if sha256 and hashlib.sha256(data).hexdigest() != sha256:
        raise PirqaInputError("the checkpoint of the model version is not the file its "
                              "training recorded (checksum mismatch); choose another version "
                              "or init_from 'none'", source=source)
    try:
        return data, load_generator(data, map_location=torch_device())
    except PirqaInputError as exc:
        raise PirqaInputError(f"the checkpoint of the model version is corrupt "
                              f"({exc.message}); choose another version or init_from 'none'",
                              source=source) from None
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        raise PirqaInputError(f"the checkpoint of the model version cannot be loaded "
                              f"({type(exc).__name__}); choose another version or init_from "
                              "'none'", source=source) from None


def load_images(ctx: JobContext, manifest: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """(id, channels, mask) of the manifest's images, checked against their checksums."""
    import hashlib

    from pirqa.mcop import load_mcop
    from pirqa.storage import ObjectNotFoundError

    out = []
    entries = manifest["images"]
    for n, entry in enumerate(entries, start=1):
        try:
            data = ctx.store.get_bytes(entry["key"])
        except ObjectNotFoundError:
            raise PirqaInputError(f"the MCOP image of projection {entry['id']} is no longer in "
                                  "the object store; submit the training again",
                                  source="images") from None
        if entry["sha256"] and hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise PirqaInputError(f"the MCOP image of projection {entry['id']} changed since "
                                  "the training started; submit the training again",
                                  source="images")
        image = load_mcop(io.BytesIO(data))
        out.append((entry["id"], image.channels, image.mask))
        ctx.progress(n / len(entries))
    return out


# ---------------------------------------------------------------------------------------------
# the job


@job_task(TRAIN_TASK)
def train_job(ctx: JobContext) -> None:
    """Train (or fine-tune) a completion model on the team's MCOP images; the gate decides."""
    from pirqa import versions
    from pirqa.model import save_generator
    from pirqa.train import TrainConfig, train

    params: TrainParams = parse_params("train", ctx.job.params)
    t0 = time.monotonic()
    with ctx.stage("data", until=0.05):
        version = prepare_version(ctx, params)
        if version.state != versions.TRAINING:  # recorded by an attempt that died just after
            with db_session() as session:
                versions.settle(session, version.id, read=ctx.store.get_bytes)
            log.info("job %s: version %s was recorded already", ctx.job.id, version.id)
            return
        images = load_images(ctx, version.manifest)
        heights = Counter(c.shape[1] for _, c, _ in images)
        height = heights.most_common(1)[0][0]  # one model per image height
        train_items, eval_items, skipped = [], [], []
        for image_id, channels, mask in images:
            if channels.shape[1] != height:
                skipped.append(image_id)
                continue
            (tc, tm), (ec, em) = split_columns(channels, mask, params.held_out)
            train_items.append((image_id, tc, tm))
            eval_items.append((image_id, ec, em))

    generator_name = version.manifest.get("generator", "tiny")
    overrides: dict[str, Any] = {}
    for name in ("discriminator", "disc_ndf", "use_sim", "use_reg"):
        if getattr(params, name) is not None:
            overrides[name] = getattr(params, name)
    crop_width = min(params.crop_width, min(m.shape[1] for _, _, m in train_items))
    config = TrainConfig.for_method(
        params.method, generator=generator_name, crop_width=crop_width,
        batch_size=params.batch_size, seed=params.seed, max_steps=params.steps,
        checkpoint_every=params.checkpoint_interval, log_every=max(1, params.steps // 100),
        eval_windows=params.eval_windows, device=str(torch_device()), **overrides)
    window = train_window(train_items, height, config.window, min_known=config.min_known)
    if window != config.window:
        config = dataclasses.replace(config, window=window)

    with ctx.stage("patchbank", until=0.1):
        key = bank_key(version.prefix.split("models/")[0], height=height, window=window,
                       min_known=config.min_known, held_out=params.held_out)
        stored = ctx.store.get_bytes(key) if ctx.store.exists(key) else None
        bank, scanned, rebuilt = update_bank(stored, train_items, window=window,
                                             min_known=config.min_known)
        if scanned or rebuilt:
            ctx.store.put_bytes(key, bank.to_bytes(), content_type=BANK_CONTENT_TYPE)

    parent_bytes = None
    init_ref = version.manifest.get("init_from")
    if version.parent_key:
        parent_bytes, _ = _read_model(ctx, version.parent_key, sha256=version.parent_sha256,
                                      source="params.init_from")
    elif isinstance(init_ref, str) and init_ref.startswith(versions.SHIPPED_PREFIX):
        parent_bytes = _shipped_bytes(init_ref)
    checkpoints = StoreCheckpoints(ctx.store, version.prefix)
    with ctx.stage("train", until=0.85) as stage:
        def report(record: dict[str, Any]) -> None:
            stage.progress(record["step"] / params.steps)

        processes = current_settings().train_processes
        if processes > 1:  # DDP through torchrun, one rank per GPU (or gloo on the CPU)
            from services.trainer.distributed import train_with_torchrun

            result = train_with_torchrun(config, train_items, nproc=processes,
                                         checkpoints=checkpoints, workdir=ctx.workdir,
                                         bank=bank, init_from=parent_bytes, log=report,
                                         map_location=torch_device())
        else:
            result = train(config, train_items, checkpoint_io=checkpoints, resume=True,
                           log=report, bank=bank, init_from=parent_bytes)
        if result.resumed_from:
            log.info("job %s: resumed training from step %d of %d", ctx.job.id,
                     result.resumed_from, params.steps)
        generator = result.generator
        assert generator is not None
        generator_bytes = save_generator(generator)
        generator_key = checkpoints.key(GENERATOR_FILE)
        ctx.store.put_bytes(generator_key, generator_bytes,
                            content_type="application/x-pirqa-generator")

    with ctx.stage("evaluate", until=0.97):
        evaluation = evaluate_candidate(ctx, version, generator, eval_items, params=params,
                                        tile=crop_width)
    last = result.history[-1] if result.history else {}
    metrics = {**evaluation,
               "training": {"steps": result.step, "resumed_from": result.resumed_from,
                            "attempt": ctx.job.attempts, "steps_this_attempt":
                            len(result.history), "seconds_this_attempt":
                            round(time.monotonic() - t0, 3), "processes": processes,
                            "config": {"method": params.method, "generator": generator_name,
                                       "crop_width": crop_width, "window": window,
                                       "batch_size": params.batch_size, "seed": params.seed,
                                       "init_from": params.init_from,
                                       "init_ref": init_ref,
                                       "discriminator": config.discriminator,
                                       "use_sim": config.use_sim, "use_reg": config.use_reg},
                            "final_losses": {k: v for k, v in last.items() if k != "step"}},
               "bank": {"windows": len(bank), "window": window, "scanned": len(scanned),
                        "rebuilt": rebuilt}}
    with ctx.stage("record", until=1.0):
        manifest = {**version.manifest, "height": height, "skipped_other_height": skipped,
                    "checkpoint_prefix": version.prefix}
        with db_session() as session:
            versions.record_evaluation(
                session, version.id, metrics=metrics, manifest=manifest,
                checkpoint_key=generator_key,
                checkpoint_sha256=versions.sha256_bytes(generator_bytes),
                checkpoint_bytes=len(generator_bytes))
            row = versions.settle(session, version.id, read=ctx.store.get_bytes)
            state = row.state
    log.info("job %s: version %s %s (%s)", ctx.job.id, version.id, state,
             metrics["gate"]["reason"])


def train_window(items: list[tuple[str, Any, Any]], height: int, configured: int | None, *,
                 min_known: float) -> int:
    """The patch-bank window: the configured one, else the paper's for the height (64 for 256
    rows, 96 for 384), halved while the training columns hold no window that is almost
    complete, so that every image height the projector makes can be trained."""
    from pirqa.patchbank import known_windows, window_for_height

    window = configured or window_for_height(height)
    while True:
        if any(len(known_windows(m, window, min_known, stride=max(1, window // 8))[0])
               for _, _, m in items):
            return window
        if configured or window <= 16:
            raise PirqaInputError(f"no {window}x{window} window with {min_known:.0%} known "
                                  "pixels in the training columns; project more structures, "
                                  "or ones with fewer gaps", source="images")
        window //= 2


def evaluate_candidate(ctx: JobContext, version: VersionInfo, generator: Any,
                       eval_items: list[tuple[str, Any, Any]], *, params: TrainParams,
                       tile: int) -> dict[str, Any]:
    """The gate's judgement of the candidate against the scope's active version, the shipped
    model and OpenCV Telea on the same held-out cases (:mod:`pirqa.evaluation.gate`, scored by
    :mod:`pirqa.evaluation.heldout`)."""
    from pirqa.complete import default_model_path
    from pirqa.evaluation import gate
    from pirqa.model import load_generator

    n_cases = max(params.eval_windows, gate.MIN_WINDOWS)
    references = {"shipped": load_generator(default_model_path(), map_location=torch_device())}
    if version.active_key:
        _, references["active"] = _read_model(ctx, version.active_key, sha256=None,
                                               source="active version")
    width = min(128, max(m.shape[1] for _, _, m in eval_items))
    scores = gate.heldout_scores(eval_items, gate.gate_methods(generator, references, tile=tile),
                                 n_cases=n_cases, width=width, seed=params.seed)
    decision = gate.judge(scores, seed=params.seed)
    return {"gate": decision.as_dict(),
            "decision": "promoted" if decision.promote else "rejected",
            "reason": decision.reason, "score": float(scores["candidate"].mean()),
            "scores": {k: float(v.mean()) for k, v in scores.items()},
            "case_scores": {k: [round(float(x), 6) for x in v] for k, v in scores.items()},
            "eval_width": width, "active_id": version.active_id}


# ---------------------------------------------------------------------------------------------
# the beat entry


@app.task(name=SCHEDULE_TASK, ignore_result=True, acks_late=False)
def schedule_training() -> list[str]:
    """Submit a fine-tuning job for each scope with enough new structures (see schedule.py)."""
    from services.trainer.schedule import submit_due_trainings

    settings = current_settings()
    with db_session() as session:
        return submit_due_trainings(session, min_new=settings.train_min_new_structures,
                                    shared_teams=settings.train_shared_teams,
                                    params=scheduled_job_params(settings),
                                    max_attempts=settings.job_max_attempts)


__all__ = ["SCHEDULE_TASK", "TRAIN_TASK", "schedule_training", "train_job"]
