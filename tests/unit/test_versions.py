"""The model-version lifecycle (pirqa.versions) on the embedded SQLite database.

tests/integration/test_versions_pg.py runs the same tests on PostgreSQL.
"""

from __future__ import annotations

import io
import struct
import uuid

import pytest
import torch
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from pirqa import jobs, versions
from pirqa.db import AuditEvent, ModelVersion, Team, make_sessionmaker


@pytest.fixture
def db_engine(sqlite_engine: Engine) -> Engine:
    return sqlite_engine


@pytest.fixture
def session(db_engine: Engine) -> Session:
    with make_sessionmaker(db_engine)() as s:
        yield s


@pytest.fixture
def team_id(session: Session) -> str:
    team = Team(name=f"t-{uuid.uuid4().hex[:8]}")
    session.add(team)
    session.commit()
    return team.id


def _checkpoint(seed: int) -> bytes:
    buf = io.BytesIO()
    torch.save({"kind": "pirqa-generator", "w": torch.full((4,), float(seed))}, buf)
    return buf.getvalue()


class Store(dict):
    def read(self, key: str) -> bytes:
        return self[key]


OPERATOR = versions.Actor("key:op", team_id=None)


def _trained(session: Session, store: Store, owner: str | None, *, promote: bool,
             seed: int = 0, team_id: str | None = None) -> ModelVersion:
    """A training job and its version, evaluated with the gate's decision ``promote``."""
    job = jobs.create_job(session, team_id=team_id or owner, kind="train",
                          idempotency_key=f"train:{uuid.uuid4().hex}")
    row = versions.start_training(session, owner=owner, name="pirqa-tiny", parent_id=None,
                                  manifest={"images": [{"id": f"img{seed}"}]}, job_id=job.id)
    assert row.state == versions.TRAINING
    data = _checkpoint(seed)
    key = f"models/{row.id}/generator.pt"
    store[key] = data
    versions.record_evaluation(session, row.id, metrics={"gate": {
        "promote": promote, "reason": "won" if promote else "lost"}}, manifest=row.manifest,
        checkpoint_key=key, checkpoint_sha256=versions.sha256_bytes(data),
        checkpoint_bytes=len(data))
    return versions.settle(session, row.id, read=store.read)


def _actions(session: Session, version_id: str) -> list[str]:
    return list(session.scalars(select(AuditEvent.action).where(
        AuditEvent.target_id == version_id).order_by(AuditEvent.created_at, AuditEvent.id)))


def test_gate_decides_and_active_is_the_one_lookup(session: Session, team_id: str) -> None:
    store = Store()
    assert versions.active(session, team_id=team_id) is None
    first = _trained(session, store, team_id, promote=True)
    assert first.state == versions.ACTIVE and first.promoted_at is not None
    assert versions.active(session, team_id=team_id).id == first.id
    lost = _trained(session, store, team_id, promote=False, seed=1)
    assert lost.state == versions.REJECTED
    assert versions.active(session, team_id=team_id).id == first.id
    second = _trained(session, store, team_id, promote=True, seed=2)
    session.refresh(first)
    assert (second.state, first.state) == (versions.ACTIVE, versions.RETIRED)
    assert versions.active(session, team_id=team_id).id == second.id
    assert _actions(session, first.id) == ["model.train", "model.evaluate", "model.promote"]
    assert _actions(session, lost.id) == ["model.train", "model.evaluate", "model.reject"]
    # the beat counts the newest finished training as seen
    assert versions.last_trained(session, team_id).id == second.id


def test_shared_model_is_the_fallback(session: Session, team_id: str) -> None:
    store = Store()
    shared = _trained(session, store, None, promote=True, team_id=team_id)
    assert versions.active(session, team_id=team_id).id == shared.id
    assert versions.active(session, team_id=team_id, shared_fallback=False) is None
    own = _trained(session, store, team_id, promote=True, seed=3)
    assert versions.active(session, team_id=team_id).id == own.id
    session.refresh(shared)
    assert shared.state == versions.ACTIVE  # another scope: not retired


def test_rollback_reactivates_a_retired_version(session: Session, team_id: str) -> None:
    store = Store()
    old = _trained(session, store, team_id, promote=True)
    new = _trained(session, store, team_id, promote=True, seed=1)
    session.refresh(old)
    assert old.state == versions.RETIRED
    back = versions.promote(session, old.id, actor=versions.Actor("key:x", team_id=team_id),
                            read=store.read)
    session.refresh(new)
    assert (back.state, new.state) == (versions.ACTIVE, versions.RETIRED)
    assert versions.active(session, team_id=team_id).id == old.id
    assert _actions(session, old.id)[-1] == "model.rollback"
    event = session.scalars(select(AuditEvent).where(AuditEvent.target_id == old.id,
                                                     AuditEvent.action == "model.rollback")
                            ).one()
    assert event.details["replaced"] == new.id and event.actor == "key:x"


def test_promotion_refuses_what_cannot_be_served(session: Session, team_id: str) -> None:
    store = Store()
    actor = versions.Actor("key:op", team_id=team_id)
    good = _trained(session, store, team_id, promote=True)
    # no checkpoint, no evaluation: a bare registered candidate
    bare = ModelVersion(team_id=team_id, name="pirqa-tiny", state=versions.CANDIDATE,
                        metrics={}, manifest={})
    session.add(bare)
    session.commit()
    with pytest.raises(versions.VersionStateError, match="no evaluation"):
        versions.promote(session, bare.id, actor=actor, read=store.read)
    bare.metrics = {"gate": {"promote": True}}
    session.commit()
    with pytest.raises(versions.VersionStateError, match="no checkpoint"):
        versions.promote(session, bare.id, actor=actor, read=store.read)
    # a rejected candidate stays rejected: the gate is not bypassed by hand
    lost = _trained(session, store, team_id, promote=False, seed=1)
    with pytest.raises(versions.VersionStateError, match="gate rejected"):
        versions.promote(session, lost.id, actor=actor, read=store.read)
    # a retired version whose file was replaced, or corrupted
    newer = _trained(session, store, team_id, promote=True, seed=2)
    store[good.checkpoint_key] = _checkpoint(99)
    with pytest.raises(versions.VersionStateError, match="checksum mismatch"):
        versions.promote(session, good.id, actor=actor, read=store.read)
    # corrupt when recorded (the checksum matches): a flipped weight byte, a truncated file
    data = _checkpoint(7)
    flipped = bytearray(data)
    at = data.index(struct.pack("<f", 7.0))
    flipped[at] ^= 0xFF
    for n, corrupt in enumerate((bytes(flipped), data[:len(data) // 2])):
        bad = ModelVersion(team_id=team_id, name="pirqa-tiny", state=versions.RETIRED,
                           metrics={"gate": {"promote": True}}, checkpoint_key=f"bad{n}.pt",
                           manifest={"checkpoint": {"sha256": versions.sha256_bytes(corrupt)}})
        session.add(bad)
        session.commit()
        store[f"bad{n}.pt"] = corrupt
        with pytest.raises(versions.VersionStateError, match="corrupt"):
            versions.promote(session, bad.id, actor=actor, read=store.read)
    del store[good.checkpoint_key]
    with pytest.raises(versions.VersionStateError, match="cannot be read"):
        versions.promote(session, good.id, actor=actor, read=store.read)
    # nothing changed on the way
    assert versions.active(session, team_id=team_id).id == newer.id


def test_only_institution_operators_manage_the_shared_model(session: Session,
                                                            team_id: str) -> None:
    store = Store()
    shared = _trained(session, store, None, promote=True, team_id=team_id)
    team_operator = versions.Actor("key:team", team_id=team_id)
    for change in (versions.retire, lambda s, i, **kw: versions.promote(s, i, read=store.read,
                                                                        **kw)):
        with pytest.raises(versions.VersionForbidden, match="institution"):
            change(session, shared.id, actor=team_operator)
    member = versions.Actor("key:m", team_id=team_id, operator=False)
    own = _trained(session, store, team_id, promote=True, seed=1)
    with pytest.raises(versions.VersionForbidden, match="operators"):
        versions.retire(session, own.id, actor=member)
    institution = versions.Actor("key:inst", team_id=None, institution=True)
    assert versions.retire(session, shared.id, actor=institution).state == versions.RETIRED
    assert versions.promote(session, shared.id, actor=institution,
                            read=store.read).state == versions.ACTIVE


@pytest.mark.parametrize("end", ["fail", "cancel", "lost"])
def test_a_training_that_ends_without_its_version_fails_it_and_frees_its_key(
        session: Session, team_id: str, end: str) -> None:
    store = Store()
    seen = _trained(session, store, team_id, promote=True)
    job = jobs.create_job(session, team_id=team_id, kind="train", idempotency_key="train:k1")
    row = versions.start_training(session, owner=team_id, name="pirqa-tiny", parent_id=None,
                                  manifest={"images": [{"id": "new"}]}, job_id=job.id)
    assert versions.last_trained(session, team_id).id == seen.id  # training: not seen yet
    assert jobs.start_attempt(session, job.id, task_id="t")
    if end == "fail":
        jobs.fail(session, job.id, error="The images are broken.")
    elif end == "cancel":
        jobs.cancel(session, job.id)
    else:  # the worker died on its last attempt; the reconciler gives up on it
        session.get(type(job), job.id).max_attempts = 1
        session.commit()
        assert jobs.requeue(session, job.id) == "failed"
    session.refresh(row)
    assert row.state == versions.FAILED and row.metrics["status"] == "failed"
    assert jobs.get_job(session, job.id).idempotency_key is None
    assert jobs.find_by_idempotency_key(session, team_id=team_id,
                                        idempotency_key="train:k1") is None
    again = jobs.create_job(session, team_id=team_id, kind="train", idempotency_key="train:k1")
    assert again.id != job.id
    # its images are not seen: the beat still finds them new
    assert versions.last_trained(session, team_id).id == seen.id
    assert _actions(session, row.id) == ["model.train", "model.fail"]


def test_settle_lost_fails_versions_whose_job_is_gone(session: Session, team_id: str) -> None:
    orphan = versions.start_training(session, owner=team_id, name="pirqa-tiny",
                                     parent_id=None, manifest={}, job_id=str(uuid.uuid4()))
    job = jobs.create_job(session, team_id=team_id, kind="train")
    running = versions.start_training(session, owner=team_id, name="pirqa-tiny",
                                      parent_id=None, manifest={}, job_id=job.id)
    settled = versions.settle_lost(session)
    assert orphan.id in settled and running.id not in settled
    session.refresh(orphan)
    session.refresh(running)
    assert (orphan.state, running.state) == (versions.FAILED, versions.TRAINING)
    assert "gone" in orphan.metrics["reason"]
    # a retried job trains its version again
    versions.resume_training(session, orphan)
    assert orphan.state == versions.TRAINING


def test_retire_leaves_the_scope_to_the_next_model(session: Session, team_id: str) -> None:
    store = Store()
    row = _trained(session, store, team_id, promote=True)
    actor = versions.Actor("key:op", team_id=team_id)
    assert versions.retire(session, row.id, actor=actor).state == versions.RETIRED
    assert versions.active(session, team_id=team_id, shared_fallback=False) is None
    training = versions.start_training(session, owner=team_id, name="pirqa-tiny",
                                       parent_id=None, manifest={}, job_id=str(uuid.uuid4()))
    with pytest.raises(versions.VersionStateError, match="still training"):
        versions.retire(session, training.id, actor=actor)
    with pytest.raises(versions.VersionStateError, match="still training"):
        versions.promote(session, training.id, actor=actor, read=store.read)


def test_model_ref_names_the_version_or_the_shipped_file(tmp_path) -> None:
    path = tmp_path / "m.pt"
    path.write_bytes(b"weights")
    assert versions.model_ref("v-1") == "v-1"
    ref = versions.model_ref(None, shipped_path=path)
    assert ref == "shipped:" + versions.sha256_bytes(b"weights")[:16]
