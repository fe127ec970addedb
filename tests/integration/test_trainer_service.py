"""The trainer service on the real stack: PostgreSQL, SeaweedFS, Redis, Celery workers.

A team projects two small walls (real ``project`` jobs, 64-row MCOP images); the beat's
scheduling function submits one ``train`` job for it however often it runs; the job
fine-tunes the shipped model (what the team's completions use) for 2 steps and records a
version with its manifest, metrics and the gate's judgement: it is not measurably better than
the shipped model and Telea, so it is rejected and the inference side keeps the shipped model.
Over HTTP, a member's 2-step ``init_from: none`` job (from scratch) is rejected too. A
second job's worker is killed with SIGKILL after the first checkpoint; the job resumes from
that checkpoint on the restarted worker, finishes once, and its version ends in a final state.
A cancelled scheduled training fails its version and frees its key: the next beat trains the
same new images.
"""

from __future__ import annotations

import math
import uuid

import pytest
from fixtures_services import Stack, seed_projection_input, wait_for, write_wall
from sqlalchemy import select
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa import versions
from pirqa.db import Artifact, Job, ModelVersion, Structure, Upload, make_engine, new_id
from pirqa.jobs import create_job, get_job, mark_enqueued
from pirqa.storage import sha256_file, store_from_settings, upload_key

pytestmark = pytest.mark.integration

# tiny and fast: patch discriminator, no VGG, a few steps on 64-row images
FAST = {"generator": "tiny", "method": "ours", "discriminator": "patch", "use_sim": False,
        "disc_ndf": 16, "crop_width": 64, "batch_size": 2, "eval_windows": 16,
        "held_out": 0.5}
PROJECTION = {"height_px": 64, "pixel_size": 0.04, "guide_height": 1.0}


@pytest.fixture(scope="module")
def engine(stack: Stack):
    q.configure(stack.settings())
    eng = make_engine(stack.database_url)
    yield eng
    eng.dispose()


def _submit(engine, *, team_id: str, kind: str, params: dict, structure_id: str | None = None,
            upload_id: str | None = None) -> str:
    with Session(engine) as session:
        job = create_job(session, team_id=team_id, kind=kind, structure_id=structure_id,
                         upload_id=upload_id, params=params)
        job_id = job.id
        mark_enqueued(session, job_id, task_id=q.enqueue_job(job_id, kind))
    return job_id


def _job(engine, job_id: str) -> Job:
    with Session(engine, expire_on_commit=False) as session:
        job = get_job(session, job_id)
        assert job is not None
        session.expunge(job)
        return job


def _finished(engine, job_id: str, timeout: float) -> Job:
    return wait_for(lambda: (j := _job(engine, job_id)).state in
                    ("succeeded", "failed", "cancelled") and j,
                    timeout=timeout, interval=0.25, what=f"job {job_id} to finish")


def _version_of(engine, job_id: str) -> ModelVersion | None:
    with Session(engine, expire_on_commit=False) as session:
        row = session.scalars(select(ModelVersion).where(ModelVersion.job_id == job_id)).first()
        if row is not None:
            session.expunge(row)
        return row


@pytest.fixture(scope="module")
def team(stack: Stack, engine, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A team with two walls, each projected by a real ``project`` job."""
    root = tmp_path_factory.mktemp("trainer-walls")
    first = root / "wall0.ply"
    seeded = seed_projection_input(stack, first, write_wall(first, length=4.0, height=1.0,
                                                            step=0.04, seed=1))
    second = root / "wall1.ply"
    footprint = write_wall(second, length=5.0, height=1.0, step=0.04, seed=2,
                           origin=(500010.0, 8600010.0, 3200.0))
    store = store_from_settings(stack.settings())
    with Session(engine) as session:
        structure = Structure(team_id=seeded.team_id, site_id=seeded.site_id, name="wall 2",
                              footprint=footprint)
        session.add(structure)
        upload_id = new_id()
        key = upload_key(seeded.team_id, upload_id, second.name)
        store.put_file(key, second)
        size = second.stat().st_size
        session.add(Upload(id=upload_id, team_id=seeded.team_id, filename=second.name,
                           size_bytes=size, sha256=sha256_file(second), part_size=size,
                           state="committed", object_key=key))
        session.commit()
        structures = [(seeded.structure_id, seeded.upload_id), (structure.id, upload_id)]
    jobs = [_submit(engine, team_id=seeded.team_id, kind="project", params=PROJECTION,
                    structure_id=s, upload_id=u) for s, u in structures]
    for job_id in jobs:
        job = _finished(engine, job_id, timeout=120)
        assert job.state == "succeeded", job.error
    return {"id": seeded.team_id, "projections": sorted(jobs)}


def _choose(team_id: str):
    from services.inferencer.completion import choose_model

    return choose_model(team_id, None)


def test_beat_submits_one_training_which_the_gate_rejects(stack: Stack, engine,
                                                         team: dict) -> None:
    from pirqa.complete import default_model_path
    from pirqa.model import load_generator
    from services.trainer.schedule import submit_due_trainings
    from services.trainer.training import idempotency_key

    assert _choose(team["id"]).key == "shipped"  # no model of its own yet
    # the shipped model's configuration: a team with no model of its own fine-tunes it
    params = {**FAST, "generator": "tiny-course", "steps": 2, "checkpoint_every": 1}
    with Session(engine) as session:
        sent = submit_due_trainings(session, min_new=2, params=params, teams=[team["id"]])
        again = submit_due_trainings(session, min_new=2, params=params, teams=[team["id"]])
        # three new structures needed: none submitted
        more = submit_due_trainings(session, min_new=3, params=params, teams=[team["id"]])
        trains = session.scalars(select(Job).where(Job.team_id == team["id"],
                                                   Job.kind == "train")).all()
        assert len(sent) == 1 and again == [] and more == []
        assert [j.id for j in trains] == sent  # two beats, one job
        assert trains[0].params["data"] == team["projections"]
        assert trains[0].params["init_from"] == "active"
    job = _finished(engine, sent[0], timeout=300)
    assert job.state == "succeeded", job.error
    assert job.progress == 1.0 and job.attempts == 1
    # run once more after the training: its data is the last model's, so nothing is due
    with Session(engine) as session:
        assert submit_due_trainings(session, min_new=1, params=params, teams=[team["id"]]) == []

    version = _version_of(engine, job.id)
    assert version is not None and version.team_id == team["id"]
    assert version.parent_id is None and version.name == "pirqa-tiny-course"
    # init_from "active" with no active version: it fine-tuned what completions use, the
    # shipped model; 2 steps do not make it measurably better, so the gate does not promote it
    assert version.manifest["init_from"] == versions.shipped_ref(default_model_path())
    m = version.metrics
    gate = m["gate"]
    assert version.state == "rejected" and version.promoted_at is None
    assert m["decision"] == "rejected" and gate["promote"] is False
    assert gate["n_windows"] >= 16
    compared = {c["reference"]: c for c in gate["comparisons"]}
    assert set(compared) == {"shipped", "telea"}  # no active version of its own yet
    assert any(not c["wins"] for c in compared.values())
    for c in compared.values():
        assert c["ci_low"] <= c["mean_diff"] <= c["ci_high"] and c["n_windows"] == gate["n_windows"]
        assert len(m["case_scores"][c["reference"]]) == gate["n_windows"]
    assert math.isfinite(m["score"]) and m["score"] == m["scores"]["candidate"]
    assert m["training"]["steps"] == 2 and m["training"]["resumed_from"] is None
    assert m["bank"]["scanned"] == 2 and m["bank"]["windows"] > 0
    # the manifest names the images and their checksums, as the artifacts recorded them
    with Session(engine) as session:
        arts = {a.job_id: a.sha256 for a in session.scalars(
            select(Artifact).where(Artifact.job_id.in_(team["projections"]),
                                   Artifact.name == "mcop.npz"))}
    assert {i["id"]: i["sha256"] for i in version.manifest["images"]} == arts
    assert version.manifest["held_out"]["fraction"] == 0.5
    assert sent[0] == job.id and job.idempotency_key == idempotency_key(
        "team", [_image(i) for i in version.manifest["images"]])
    store = store_from_settings(stack.settings())
    prefix = f"teams/{team['id']}/models/{version.id}/"
    assert version.checkpoint_key == prefix + "generator.pt"
    assert version.manifest["checkpoint"]["sha256"] == versions.sha256_bytes(
        store.get_bytes(version.checkpoint_key))
    assert store.exists(prefix + "last.pt")
    assert any(o.key.startswith(f"teams/{team['id']}/trainer/patchbank-h64-")
               for o in store.list(f"teams/{team['id']}/trainer/"))
    assert load_generator(store.get_bytes(version.checkpoint_key)) is not None
    # the inference side keeps the shipped model
    assert _choose(team["id"]).key == "shipped"


def _image(entry: dict):
    from services.trainer.training import ImageSource

    return ImageSource(**entry)


def test_training_worker_killed_resumes_from_its_checkpoint(stack: Stack, engine,
                                                            team: dict) -> None:
    from pirqa.train import read_checkpoint

    store = store_from_settings(stack.settings())
    steps = 12
    job_id = _submit(engine, team_id=team["id"], kind="train",
                     params={**FAST, "steps": steps, "checkpoint_every": 2,
                             "init_from": "none", "seed": 3})

    def checkpointed() -> int:
        version = _version_of(engine, job_id)
        if version is None:
            return 0
        data = store.get_bytes(f"teams/{team['id']}/models/{version.id}/last.pt")
        return int(read_checkpoint(data)["step"])

    step = wait_for(checkpointed, timeout=240, interval=0.2, what="the first checkpoint")
    stack.procs["training"].kill9()  # the worker and its pool child, at once
    assert 0 < step < steps, step
    assert _job(engine, job_id).state == "running"
    assert _version_of(engine, job_id).state == "training"
    stack.worker("training")
    # the reconciler sees the heartbeat stop and sends the job again
    job = _finished(engine, job_id, timeout=300)
    assert job.state == "succeeded", job.error
    assert job.attempts == 2 and job.progress == 1.0

    version = _version_of(engine, job_id)
    assert version is not None
    training = version.metrics["training"]
    assert training["resumed_from"] >= step > 0  # not from step 0
    assert training["steps"] == steps
    assert training["steps_this_attempt"] == steps - training["resumed_from"]
    assert training["attempt"] == 2
    assert version.metrics["bank"]["scanned"] == 0  # the bank held both images already
    # it ended in a final state, the one its gate decided
    gate = version.metrics["gate"]
    assert version.state == ("active" if gate["promote"] else "rejected")
    with Session(engine) as session:
        trained = session.scalars(select(ModelVersion).where(ModelVersion.job_id == job_id)
                                  ).all()
    assert len(trained) == 1  # one version for the job, across both attempts


def test_cancelled_scheduled_training_does_not_stall_the_next_beat(stack: Stack, engine,
                                                                  team: dict) -> None:
    from pirqa.jobs import cancel
    from services.trainer.schedule import submit_due_trainings

    # a re-projection of one wall: a new image the team's last model has not seen
    with Session(engine) as session:
        first = session.get(Job, team["projections"][0])
        structure_id, upload_id = first.structure_id, first.upload_id
    reprojected = _submit(engine, team_id=team["id"], kind="project", params=PROJECTION,
                          structure_id=structure_id, upload_id=upload_id)
    assert _finished(engine, reprojected, timeout=120).state == "succeeded"
    params = {**FAST, "steps": 2000, "checkpoint_every": 1000}
    with Session(engine) as session:
        sent = submit_due_trainings(session, min_new=1, params=params, teams=[team["id"]])
        assert len(sent) == 1
        key = _job(engine, sent[0]).idempotency_key
        assert key is not None
        cancel(session, sent[0])
    assert _finished(engine, sent[0], timeout=30).state == "cancelled"
    assert _job(engine, sent[0]).idempotency_key is None  # freed
    # the next beat sends the same images again, under the same key
    with Session(engine) as session:
        again = submit_due_trainings(session, min_new=1, params=params, teams=[team["id"]])
        assert len(again) == 1 and again != sent
        job = _job(engine, again[0])
        assert job.idempotency_key == key
        assert reprojected in job.params["data"]
        cancel(session, again[0])
    # whenever the worker got to it, the cancelled job's version (if any) ended failed
    cancelled = _version_of(engine, sent[0])
    assert cancelled is None or cancelled.state == "failed"


def test_bad_training_params_fail_the_job_naming_them(stack: Stack, engine, team: dict) -> None:
    job_id = _submit(engine, team_id=team["id"], kind="train",
                     params={**FAST, "steps": 0, "tag": str(uuid.uuid4())})
    job = _finished(engine, job_id, timeout=60)
    assert job.state == "failed" and "tag" in (job.error or "")
    job_id = _submit(engine, team_id=team["id"], kind="train", params={**FAST, "steps": 0})
    job = _finished(engine, job_id, timeout=60)
    assert job.state == "failed" and job.error.startswith("params.steps:")


def test_shared_model_plan_takes_the_opted_in_teams_images(stack: Stack, engine,
                                                          team: dict) -> None:
    from services.trainer.schedule import current_images, due_trainings
    from services.trainer.training import idempotency_key

    with Session(engine) as session:
        # no team opted in: no institution-wide training
        assert due_trainings(session, min_new=1, teams=[]) == []
        plans = due_trainings(session, min_new=2, shared_teams=[team["id"], str(uuid.uuid4())],
                              teams=[])
        # the newest projection of each structure (another test may have re-projected one)
        newest = [i.id for i in current_images(session, [team["id"]])]
    assert len(plans) == 1
    plan = plans[0]
    # the shared scope has no model yet: every opted-in structure is new to it
    assert (plan.scope, plan.team_id, plan.new) == ("shared", team["id"], 2)
    assert [i.id for i in plan.images] == newest and len(newest) == 2
    assert plan.idempotency_key == idempotency_key("shared", plan.images)
    assert plan.idempotency_key != idempotency_key("team", plan.images)


def test_over_http_a_from_scratch_candidate_is_rejected_and_cannot_be_promoted(
        stack: Stack, engine, team: dict, live_api: str) -> None:
    """Over the API: a member's 2-step ``init_from: none`` training is judged by the gate,
    rejected, and an operator cannot promote it either; the completion model stays put."""
    import httpx

    from pirqa.commands.admin import create_key
    from pirqa.db import Team

    with Session(engine) as session:
        name = session.get(Team, team["id"]).name
    keys = {role: create_key(stack.database_url, team=name, role=role)[1]
            for role in ("member", "operator")}
    before = _choose(team["id"]).key
    with httpx.Client(base_url=live_api, timeout=30) as http:
        def auth(role: str) -> dict:
            return {"Authorization": f"Bearer {keys[role]}"}

        r = http.post("/v1/jobs", headers=auth("member"), json={
            "kind": "train", "params": {**FAST, "steps": 2, "init_from": "none", "seed": 5}})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        job = wait_for(lambda: (j := http.get(f"/v1/jobs/{job_id}", headers=auth("member"))
                                .json())["state"] in ("succeeded", "failed") and j,
                       timeout=300, interval=0.5, what="the training over HTTP")
        assert job["state"] == "succeeded", job["error"]
        models = http.get("/v1/models?limit=1000", headers=auth("member")).json()["items"]
        mine = [m for m in models if m["job_id"] == job_id]
        assert len(mine) == 1 and mine[0]["state"] == "rejected"
        gate = mine[0]["metrics"]["gate"]
        assert gate["promote"] is False and gate["n_windows"] >= 16
        assert {c["reference"] for c in gate["comparisons"]} >= {"shipped", "telea"}
        r = http.post(f"/v1/models/{mine[0]['id']}/promote", headers=auth("operator"))
        assert r.status_code == 409 and "gate rejected" in r.json()["error"]["message"]
    assert _choose(team["id"]).key == before
