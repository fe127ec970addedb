"""Model versions: their lifecycle, the one lookup of the active version, promotion, rollback.

::

    training ──record_evaluation──▶ candidate ──gate wins / promote──▶ active ──retire──▶ retired
       │                               └──────gate loses──▶ rejected           ▲           │
       └──job failed, cancelled or lost──▶ failed                              └─promote───┘
                                                                                 (rollback)

* A version is created in ``training`` by its training job (:func:`start_training`). It leaves
  that state whatever happens: evaluated (``candidate``, then ``active`` or ``rejected`` by the
  gate of :mod:`pirqa.evaluation.gate`), or ``failed`` when its job fails, is cancelled or is
  lost (:func:`fail_training`, called from :mod:`pirqa.jobs`, and :func:`settle_lost`, the
  beat's sweep). A failed version frees its job's idempotency key and its images: the beat
  does not count them as seen (:func:`last_trained`), so retraining never stalls.
* There is **one active version per scope** (a team, or the institution: ``team_id`` NULL).
  :func:`active` is the only lookup of it: completions, the trainer and the API all use it.
* :func:`promote` is the only way to make a version active, for the gate and for operators
  alike, under one locking discipline (:func:`_lock_scope`: every version row of the scope,
  in id order, ``FOR UPDATE``). It refuses a version that has no checkpoint, no evaluation,
  a checkpoint whose bytes are not the recorded ones or not a readable file, and a version the
  gate rejected. Promoting a retired version is a rollback. Only operators of the institution
  may promote or retire the institution's shared model.
* Every transition writes an audit event (``model.*``) in its own transaction.

No torch here: the API imports this module. A checkpoint is checked by its sha256 and as a
readable zip archive (the format ``torch.save`` writes), which is what the API can afford.
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import Select, or_, select, update
from sqlalchemy.orm import Session

from pirqa.db.models import AuditEvent, Job, ModelVersion, utcnow
from pirqa.errors import PirqaInputError

TRAINING, CANDIDATE, ACTIVE, RETIRED, REJECTED, FAILED = (
    "training", "candidate", "active", "retired", "rejected", "failed")
STATES = (TRAINING, CANDIDATE, ACTIVE, RETIRED, REJECTED, FAILED)
FINAL = (ACTIVE, RETIRED, REJECTED, FAILED)
# versions whose training finished: their images count as seen by the scope
SEEN_DATA = (CANDIDATE, ACTIVE, RETIRED, REJECTED)
PROMOTABLE = (CANDIDATE, RETIRED)
ADAPTATION = "adaptation"  # manifest["source"] of weights a completion adapted to its structure
SHIPPED_PREFIX = "shipped:"


class VersionStateError(PirqaInputError):
    """A transition the version's state or contents do not allow (the API answers 409)."""


class VersionForbidden(PirqaInputError):
    """The caller may not change this version (the API answers 403)."""


@dataclass(frozen=True)
class Actor:
    """Who changes a version, as the audit log names them.

    ``institution``: an operator of the institution, who may manage the shared model.
    """

    name: str  # "worker", "cli", "key:<prefix>"
    team_id: str | None = None
    operator: bool = True
    institution: bool = False
    api_key_id: str | None = None
    client_addr: str | None = None


WORKER = Actor("worker", institution=True)


def owner_filter(owner: str | None) -> Any:
    """The WHERE clause of one scope: a team's versions, or the institution's."""
    return ModelVersion.team_id.is_(None) if owner is None else ModelVersion.team_id == owner


def _audit(session: Session, actor: Actor, action: str, row: ModelVersion,
           details: dict[str, Any]) -> None:
    session.add(AuditEvent(team_id=row.team_id or actor.team_id, api_key_id=actor.api_key_id,
                           actor=actor.name, action=action, target_type="model_version",
                           target_id=row.id, client_addr=actor.client_addr,
                           details={"name": row.name, **details}, created_at=utcnow()))


# ---------------------------------------------------------------------------------------------
# lookups


def active(session: Session, *, team_id: str | None, shared_fallback: bool = True
           ) -> ModelVersion | None:
    """The active version a scope uses: the team's own, else (``shared_fallback``) the
    institution's. ``team_id=None`` asks for the institution's alone."""
    owners: list[str | None] = [team_id]
    if team_id is not None and shared_fallback:
        owners.append(None)
    for owner in owners:
        row = session.scalars(select(ModelVersion).where(
            owner_filter(owner), ModelVersion.state == ACTIVE,
            ModelVersion.checkpoint_key.is_not(None))
            .order_by(ModelVersion.promoted_at.desc(), ModelVersion.id)).first()
        if row is not None:
            return row
    return None


def for_job(session: Session, job_id: str) -> ModelVersion | None:
    """The version a training job made (or is making)."""
    return session.scalars(select(ModelVersion).where(ModelVersion.job_id == job_id)).first()


def last_trained(session: Session, owner: str | None) -> ModelVersion | None:
    """The scope's newest version whose training finished (failed ones saw nothing; one
    adapted to a single structure by a completion did not see the scope's images)."""
    source = ModelVersion.manifest["source"].as_string()
    return session.scalars(select(ModelVersion).where(
        owner_filter(owner), ModelVersion.state.in_(SEEN_DATA),
        or_(source.is_(None), source != ADAPTATION))
        .order_by(ModelVersion.created_at.desc(), ModelVersion.id).limit(1)).first()


def visible(session: Session, *, team_id: str, model_id: str) -> ModelVersion | None:
    """The version if the team may see it (its own or the institution's)."""
    row = session.get(ModelVersion, model_id)
    if row is None or (row.team_id is not None and row.team_id != team_id):
        return None
    return row


def versions_query(*, team_id: str, state: str | None = None) -> Select:
    """The versions a team can see (its own and the institution's), newest first."""
    stmt = select(ModelVersion).where(or_(ModelVersion.team_id == team_id,
                                          ModelVersion.team_id.is_(None)))
    if state:
        stmt = stmt.where(ModelVersion.state == state)
    return stmt.order_by(ModelVersion.created_at.desc(), ModelVersion.id)



# ---------------------------------------------------------------------------------------------
# the trace of a completion


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def shipped_ref(path: str | Path) -> str:
    """``shipped:<first 16 hex digits of the sha256>`` of the model shipped with Pirqa."""
    return SHIPPED_PREFIX + sha256_bytes(Path(path).read_bytes())[:16]


def model_file_ref(path: str | Path, *, shipped: bool) -> str:
    """The ref of a completion run from a file (the CLI): ``shipped:`` or ``file:`` and the
    first 16 hex digits of its sha256."""
    return ("" if shipped else "file:") + (shipped_ref(path) if shipped else
                                           sha256_bytes(Path(path).read_bytes())[:16])


def model_ref(version_id: str | None, *, shipped_path: str | Path | None = None) -> str:
    """What a completion records as its model: the version id, or the shipped model's ref."""
    if version_id is not None:
        return version_id
    if shipped_path is None:
        raise PirqaInputError("a completion without a version needs the shipped model's path",
                              source="model")
    return shipped_ref(shipped_path)


# ---------------------------------------------------------------------------------------------
# the lifecycle


def start_training(session: Session, *, owner: str | None, name: str, parent_id: str | None,
                   manifest: dict[str, Any], job_id: str) -> ModelVersion:
    """Create the ``training`` version of a training job (commits)."""
    row = ModelVersion(team_id=owner, name=name, parent_id=parent_id, state=TRAINING,
                       metrics={"status": TRAINING}, manifest=dict(manifest), job_id=job_id,
                       created_at=utcnow())
    session.add(row)
    session.flush()
    _audit(session, WORKER, "model.train", row, {"job_id": job_id, "parent_id": parent_id})
    session.commit()
    return row


def register_adapted(session: Session, *, team_id: str, name: str, parent_id: str | None,
                     job_id: str, checkpoint_key: str, checkpoint_sha256: str,
                     checkpoint_bytes: int, adaptation: dict[str, Any]) -> ModelVersion:
    """Record the weights a completion adapted to its structure as a ``candidate`` of the
    team (commits); a retried job gets its earlier row back.

    Only the adaptation judged them (on held-out columns of that one structure), so the gate's
    entry says not to promote: an operator may, after looking at the numbers.
    """
    row = session.scalars(select(ModelVersion).where(
        ModelVersion.job_id == job_id, ModelVersion.team_id == team_id)).first()
    if row is not None:
        return row
    checkpoint = {"key": checkpoint_key, "sha256": checkpoint_sha256,
                  "bytes": int(checkpoint_bytes)}
    row = ModelVersion(
        team_id=team_id, name=name, parent_id=parent_id, state=CANDIDATE,
        metrics={"adaptation": adaptation,
                 "gate": {"promote": False, "reason": "adapted to one structure by completion "
                          f"job {job_id}; not compared on the team's images"}},
        manifest={"source": ADAPTATION, "checkpoint": checkpoint}, checkpoint_key=checkpoint_key,
        job_id=job_id, created_at=utcnow())
    session.add(row)
    session.flush()
    _audit(session, WORKER, "model.adapt", row, {"job_id": job_id, "parent_id": parent_id})
    session.commit()
    return row


def site_adapted(session: Session, *, team_id: str, site_id: str,
                 exclude_job: str | None = None) -> ModelVersion | None:
    """The newest weights a completion of ``team_id`` adapted to a structure of ``site_id``
    (a candidate with a checkpoint): where the next structure of the site starts from, when
    they do better on its held-out columns than the active model."""
    from pirqa.db.models import Structure

    rows = session.scalars(
        select(ModelVersion).join(Job, Job.id == ModelVersion.job_id)
        .join(Structure, Structure.id == Job.structure_id)
        .where(ModelVersion.team_id == team_id, ModelVersion.state == CANDIDATE,
               ModelVersion.checkpoint_key.is_not(None), Structure.site_id == site_id,
               ModelVersion.manifest["source"].as_string() == ADAPTATION)
        .order_by(ModelVersion.created_at.desc(), ModelVersion.id).limit(5))
    return next((r for r in rows if r.job_id != exclude_job), None)


def resume_training(session: Session, row: ModelVersion) -> ModelVersion:
    """A retried job trains its failed version again: back to ``training`` (commits)."""
    if row.state == FAILED:
        row.state = TRAINING
        row.metrics = {**(row.metrics or {}), "status": TRAINING}
        _audit(session, WORKER, "model.train", row, {"job_id": row.job_id, "resumed": True})
        session.commit()
    return row


def record_evaluation(session: Session, version_id: str, *, metrics: dict[str, Any],
                      manifest: dict[str, Any], checkpoint_key: str, checkpoint_sha256: str,
                      checkpoint_bytes: int) -> ModelVersion:
    """Store what the training made and how it scored: ``training`` → ``candidate``.

    ``metrics`` must hold the gate's judgement under ``"gate"`` (commits).
    """
    if not isinstance(metrics.get("gate"), dict) or "promote" not in metrics["gate"]:
        raise VersionStateError("a version's evaluation needs the gate's judgement",
                                source="metrics.gate")
    row = session.get(ModelVersion, version_id, with_for_update=True)
    if row is None:
        raise VersionStateError("the job's model version was deleted while it trained",
                                source="model_version")
    if row.state not in (TRAINING, FAILED):
        raise VersionStateError(f"model version {row.id} is {row.state}, not training",
                                source="model_version")
    row.state = CANDIDATE
    row.metrics = metrics
    row.manifest = {**manifest, "checkpoint": {"key": checkpoint_key,
                                               "sha256": checkpoint_sha256,
                                               "bytes": int(checkpoint_bytes)}}
    row.checkpoint_key = checkpoint_key
    _audit(session, WORKER, "model.evaluate", row, {"promote": metrics["gate"]["promote"],
                                                    "reason": metrics["gate"].get("reason")})
    session.commit()
    return row


def settle(session: Session, version_id: str, *, read: Callable[[str], bytes]) -> ModelVersion:
    """Apply the gate's judgement of a candidate: promote it, or reject it (commits)."""
    row = session.get(ModelVersion, version_id)
    if row is None:
        raise VersionStateError("the job's model version was deleted while it trained",
                                source="model_version")
    if row.state != CANDIDATE:
        return row  # settled by an earlier attempt
    gate = (row.metrics or {}).get("gate") or {}
    reason = gate.get("reason")
    if gate.get("promote"):
        try:
            return promote(session, version_id, actor=WORKER, read=read, reason=reason)
        except VersionStateError as exc:  # won the comparison, but cannot be served
            reason = exc.message
    row = session.get(ModelVersion, version_id, with_for_update=True)
    if row is None:
        raise VersionStateError("the job's model version was deleted while it was judged",
                                source="model_version")
    row.state = REJECTED
    row.retired_at = utcnow()
    row.metrics = {**row.metrics, "gate": {**gate, "promote": False, "reason": reason}}
    _audit(session, WORKER, "model.reject", row, {"reason": reason})
    session.commit()
    return row


def fail_training(session: Session, *, job_id: str, reason: str,
                  actor: Actor = WORKER) -> ModelVersion | None:
    """Fail the ``training`` version of a job that failed, was cancelled or was lost, and
    free the job's idempotency key so the same data can be submitted again (commits)."""
    row = session.scalars(select(ModelVersion).where(ModelVersion.job_id == job_id,
                                                     ModelVersion.state == TRAINING)
                          .with_for_update()).first()
    session.execute(update(Job).where(Job.id == job_id, Job.kind == "train",
                                      Job.state.in_(("failed", "cancelled")))
                    .values(idempotency_key=None).execution_options(synchronize_session=False))
    if row is not None:
        row.state = FAILED
        row.retired_at = utcnow()
        row.metrics = {**(row.metrics or {}), "status": FAILED, "reason": reason}
        _audit(session, actor, "model.fail", row, {"job_id": job_id, "reason": reason})
    session.commit()
    return row


def settle_lost(session: Session) -> list[str]:
    """Fail every ``training`` version whose job ended without it, or is gone; return their
    ids. The beat runs this before it looks for due trainings."""
    rows = session.execute(
        select(ModelVersion.id, ModelVersion.job_id, Job.state)
        .outerjoin(Job, Job.id == ModelVersion.job_id)
        .where(ModelVersion.state == TRAINING)).all()
    failed = []
    for version_id, job_id, job_state in rows:
        if job_state in (None, "failed", "cancelled", "succeeded"):
            why = ("its training job is gone" if job_state is None
                   else f"its training job {job_state} without recording it")
            if job_id is None:
                row = session.get(ModelVersion, version_id)
                if row is None:  # deleted meanwhile: nothing to fail
                    continue
                row.state, row.retired_at = FAILED, utcnow()
                row.metrics = {**(row.metrics or {}), "status": FAILED, "reason": why}
                _audit(session, WORKER, "model.fail", row, {"reason": why})
                session.commit()
            else:
                fail_training(session, job_id=job_id, reason=why)
            failed.append(version_id)
    # failed and cancelled trainings of failed versions hold no key either
    session.execute(update(Job).where(
        Job.kind == "train", Job.state.in_(("failed", "cancelled")),
        Job.idempotency_key.is_not(None),
        Job.id.in_(select(ModelVersion.job_id).where(ModelVersion.state == FAILED)))
        .values(idempotency_key=None).execution_options(synchronize_session=False))
    session.commit()
    return failed


# ---------------------------------------------------------------------------------------------
# promotion, retirement, rollback


def _lock_scope(session: Session, owner: str | None) -> list[ModelVersion]:
    """Lock every version row of the scope, in id order (FOR UPDATE; SQLite serialises
    writers anyway): the one locking discipline of every promotion and retirement."""
    return list(session.scalars(select(ModelVersion).where(owner_filter(owner))
                                .order_by(ModelVersion.id).with_for_update()))


def _locked_for_change(session: Session, version_id: str, actor: Actor) -> ModelVersion:
    """The version, checked against ``actor``, with its scope locked and its state fresh."""
    row = session.get(ModelVersion, version_id)
    if row is None:
        raise VersionStateError(f"model version {version_id} does not exist", source="model_id")
    _may_manage(actor, row)
    _lock_scope(session, row.team_id)
    session.refresh(row)
    return row


def _may_manage(actor: Actor, row: ModelVersion) -> None:
    if not actor.operator:
        raise VersionForbidden("only operators promote or retire model versions",
                               source="model_id")
    if row.team_id is None and not actor.institution:
        raise VersionForbidden("the institution's shared model is managed by the "
                               "institution's operators only", source="model_id")
    if row.team_id is not None and actor.team_id not in (None, row.team_id) \
            and not actor.institution:
        raise VersionForbidden("this model version belongs to another team", source="model_id")


def checkpoint_problem(row: ModelVersion, read: Callable[[str], bytes]) -> str | None:
    """Why the version's checkpoint cannot be served, or None when it can."""
    if not row.checkpoint_key:
        return "it has no checkpoint"
    recorded = (row.manifest or {}).get("checkpoint") or {}
    try:
        data = read(row.checkpoint_key)
    except Exception as exc:  # noqa: BLE001 - any store error means: not readable
        return f"its checkpoint cannot be read ({type(exc).__name__})"
    if not recorded.get("sha256"):
        return "its checkpoint has no recorded checksum"
    if sha256_bytes(data) != recorded["sha256"]:
        return "its checkpoint is not the file the training recorded (checksum mismatch)"
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            if archive.testzip() is not None:
                return "its checkpoint file is corrupt"
    except zipfile.BadZipFile:
        return "its checkpoint file is corrupt"
    return None


def promote(session: Session, version_id: str, *, actor: Actor, read: Callable[[str], bytes],
            reason: str | None = None, now: datetime | None = None) -> ModelVersion:
    """Make the version the scope's active one; the active one retires (commits).

    Promoting a retired version is a rollback (audited as ``model.rollback``). Raises
    :class:`VersionStateError` for a version in training, failed or rejected, or without a
    checkpoint, an evaluation or a readable checkpoint matching its checksum;
    :class:`VersionForbidden` when ``actor`` may not manage it.
    """
    row = _locked_for_change(session, version_id, actor)
    if row.state == ACTIVE:
        session.commit()
        return row
    if row.state not in PROMOTABLE:
        why = {TRAINING: "it is still training",
               FAILED: "its training failed",
               REJECTED: "the gate rejected it: "
                         + str(((row.metrics or {}).get("gate") or {}).get("reason", ""))}
        session.rollback()
        raise VersionStateError(f"model version {row.id} cannot be promoted: "
                                f"{why.get(row.state, row.state)}", source="model_id")
    gate = (row.metrics or {}).get("gate")
    problem = None if isinstance(gate, dict) and gate.get("promote") is not None \
        else "it has no evaluation"
    problem = problem or checkpoint_problem(row, read)
    if problem:
        session.rollback()
        raise VersionStateError(f"model version {row.id} cannot be promoted: {problem}",
                                source="model_id")
    now = now or utcnow()
    was = row.state
    previous = None
    for other in session.scalars(select(ModelVersion).where(
            owner_filter(row.team_id), ModelVersion.state == ACTIVE, ModelVersion.id != row.id)):
        other.state, other.retired_at = RETIRED, now
        previous = other.id
    row.state, row.promoted_at, row.retired_at = ACTIVE, now, None
    _audit(session, actor, "model.rollback" if was == RETIRED else "model.promote", row,
           {"was": was, "replaced": previous, "reason": reason})
    session.commit()
    return row


def retire(session: Session, version_id: str, *, actor: Actor) -> ModelVersion:
    """Retire an active or candidate version (commits); the scope then has no active one of
    its own and completions use the next model in :func:`active`'s order."""
    row = _locked_for_change(session, version_id, actor)
    if row.state in (RETIRED, REJECTED, FAILED):
        session.commit()
        return row
    if row.state == TRAINING:
        session.rollback()
        raise VersionStateError(f"model version {row.id} is still training; cancel its job "
                                "instead", source="model_id")
    was = row.state
    row.state, row.retired_at = RETIRED, utcnow()
    _audit(session, actor, "model.retire", row, {"was": was})
    session.commit()
    return row


__all__ = ["ACTIVE", "CANDIDATE", "FAILED", "REJECTED", "RETIRED", "STATES", "TRAINING",
           "Actor", "VersionForbidden", "VersionStateError", "active", "checkpoint_problem",
           "fail_training", "for_job", "last_trained", "model_file_ref", "model_ref",
           "promote", "record_evaluation", "resume_training", "retire", "settle",
           "settle_lost", "shipped_ref", "start_training", "versions_query", "visible"]
