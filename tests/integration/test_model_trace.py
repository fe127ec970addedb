"""Every completion names its model, and a rollback restores the previous outputs bit for bit.

On the real stack (PostgreSQL, SeaweedFS, Redis, the inference worker): a team has two model
versions with real generator checkpoints, promoted one after the other through
:mod:`pirqa.versions` (the gate's judgement is written as a win: the gate itself is tested in
test_trainer_service.py and tests/unit/test_gate.py). Unpinned ``complete`` jobs run with v1
active, with v2 active, and after a rollback to v1; each records the version it used
(``result.model_ref``, ``model_version_id``, report.json), and the third's outputs are the
first's, bit for bit.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from fixtures_services import Stack, seed_projection_input, wait_for, write_wall
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa import versions
from pirqa.db import Job, make_engine
from pirqa.jobs import create_job, list_artifacts, mark_enqueued, start_attempt, succeed
from pirqa.storage import store_from_settings

pytestmark = pytest.mark.integration

# no per-structure adaptation: it runs on a time budget, so even one model twice would differ
PARAMS = {"guide_height": 1.4, "mesh": False, "height_px": 128, "pixel_size": 0.04,
          "tile": 256, "adapt_minutes": 0}


def _version(session: Session, store, team_id: str, data: bytes) -> str:
    job = create_job(session, team_id=team_id, kind="train")
    row = versions.start_training(session, owner=team_id, name="pirqa-tiny", parent_id=None,
                                  manifest={"images": []}, job_id=job.id)
    key = f"teams/{team_id}/models/{row.id}/generator.pt"
    store.put_bytes(key, data)
    versions.record_evaluation(session, row.id, metrics={"gate": {"promote": True,
                                                                  "reason": "test"}},
                               manifest={}, checkpoint_key=key,
                               checkpoint_sha256=versions.sha256_bytes(data),
                               checkpoint_bytes=len(data))
    assert versions.settle(session, row.id, read=store.get_bytes).state == versions.ACTIVE
    # the job ends as its training has (after the version is settled: the beat fails a
    # training version whose job ended); left queued, the reconciler would send it to run
    start_attempt(session, job.id, task_id=None)
    succeed(session, job.id)
    return row.id


def _complete(engine, store, seeded) -> tuple[Job, dict, np.ndarray, str]:
    with Session(engine, expire_on_commit=False) as session:
        job = create_job(session, team_id=seeded.team_id, kind="complete", params=PARAMS,
                         structure_id=seeded.structure_id, upload_id=seeded.upload_id)
        mark_enqueued(session, job.id, task_id=q.enqueue_job(job.id, "complete"))
        job_id = job.id

    def finished():
        with Session(engine, expire_on_commit=False) as session:
            j = session.get(Job, job_id, populate_existing=True)
            return j if j.state in ("succeeded", "failed", "cancelled") else None

    job = wait_for(finished, timeout=240, interval=0.5, what=f"completion {job_id}")
    assert job.state == "succeeded", job.error
    with Session(engine) as session:
        arts = {a.name: a for a in list_artifacts(session, job_id)}
        report = json.loads(store.get_bytes(arts["report.json"].object_key))
        npz = np.load(io.BytesIO(store.get_bytes(arts["output.mcop.npz"].object_key)))
        channels = np.array(npz["channels"])
        ply = arts["completed.ply"].sha256
    return job, report, channels, ply


def test_completions_name_their_version_and_rollback_restores_outputs(stack: Stack,
                                                                       tmp_path) -> None:
    from pirqa.complete import default_model_path
    from pirqa.model import GENERATOR_CONFIGS, Generator, save_generator

    q.configure(stack.settings())
    engine = make_engine(stack.database_url)
    store = store_from_settings(stack.settings())
    cloud = tmp_path / "wall.ply"
    seeded = seed_projection_input(stack, cloud, write_wall(cloud, length=4.0, height=1.0,
                                                            step=0.04, seed=7))
    torch.manual_seed(11)
    other = save_generator(Generator(GENERATOR_CONFIGS["tiny"]))
    try:
        with Session(engine, expire_on_commit=False) as session:
            v1 = _version(session, store, seeded.team_id, default_model_path().read_bytes())
        first, report1, out1, ply1 = _complete(engine, store, seeded)
        with Session(engine, expire_on_commit=False) as session:
            v2 = _version(session, store, seeded.team_id, other)
        second, report2, out2, ply2 = _complete(engine, store, seeded)
        with Session(engine, expire_on_commit=False) as session:
            back = versions.promote(session, v1, actor=versions.Actor(
                "key:op", team_id=seeded.team_id), read=store.get_bytes)
            assert back.state == versions.ACTIVE
        third, report3, out3, ply3 = _complete(engine, store, seeded)
    finally:
        engine.dispose()
    # every completion names the exact version it used, in the job and in report.json
    for job, report, version in ((first, report1, v1), (second, report2, v2),
                                 (third, report3, v1)):
        assert job.model_version_id == version  # unpinned, recorded by the worker
        assert job.result["model_ref"] == report["model_ref"] == version
    assert report1["points_synthesised"] > 0  # the guide is above the wall: there is a gap
    assert not np.array_equal(out1, out2)  # another model, other outputs
    # the rollback restores the first outputs bit for bit
    assert np.array_equal(out1, out3) and out1.dtype == out3.dtype
    assert ply1 == ply3 != ply2
