"""Weights a completion adapted to its structure: a team candidate (source "adaptation") that
an operator may promote, that a retried job does not register twice, and that does not count
as the scope's last training (the beat's new-image count)."""

from __future__ import annotations

import uuid

from sqlalchemy import Engine
from sqlalchemy.orm import Session
from test_versions import Store, _checkpoint, _trained

from pirqa import jobs, versions
from pirqa.db import Team, make_sessionmaker


def test_adapted_weights_are_a_candidate_that_the_beat_does_not_count(
        sqlite_engine: Engine) -> None:
    with make_sessionmaker(sqlite_engine)() as session:
        session: Session
        team = Team(name=f"t-{uuid.uuid4().hex[:8]}")
        session.add(team)
        session.commit()
        store = Store()
        trained = _trained(session, store, team.id, promote=True)
        assert versions.last_trained(session, team.id).id == trained.id
        job = jobs.create_job(session, team_id=team.id, kind="complete")
        data = _checkpoint(5)
        key = f"teams/{team.id}/models/adapted-{job.id}/generator.pt"
        store[key] = data
        kwargs = {"team_id": team.id, "name": "adapted", "parent_id": trained.id,
                  "job_id": job.id, "checkpoint_key": key,
                  "checkpoint_sha256": versions.sha256_bytes(data),
                  "checkpoint_bytes": len(data), "adaptation": {"adopted": True, "steps": 3}}
        row = versions.register_adapted(session, **kwargs)
        assert row.state == versions.CANDIDATE and row.manifest["source"] == "adaptation"
        assert row.metrics["adaptation"]["steps"] == 3
        assert row.metrics["gate"]["promote"] is False and row.parent_id == trained.id
        assert versions.register_adapted(session, **kwargs).id == row.id  # a retried job
        # the scope's last training is still the trained version: new images keep counting
        assert versions.last_trained(session, team.id).id == trained.id
        assert versions.active(session, team_id=team.id).id == trained.id
        # an operator who looked at the numbers may promote it
        promoted = versions.promote(session, row.id, actor=versions.Actor(
            "key:op", team_id=team.id), read=store.read)
        assert promoted.state == versions.ACTIVE
        assert versions.active(session, team_id=team.id).id == row.id
