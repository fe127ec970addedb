"""The ``complete`` job's choices on the real stack (PostgreSQL, SeaweedFS, Redis, the inference
worker): a method, the evidence gate, site adaptation, and the same one-line refusals as
``pirqa complete`` for bad choices."""

from __future__ import annotations

import json
from datetime import UTC

import pytest
from fixtures_services import Stack, seed_projection_input, wait_for, write_wall
from sqlalchemy.orm import Session

import pirqa.queue as q
from pirqa.db import Job, ModelVersion, make_engine
from pirqa.jobs import create_job, list_artifacts, mark_enqueued, start_attempt, succeed
from pirqa.storage import store_from_settings

pytestmark = pytest.mark.integration

BASE = {"guide_height": 1.4, "mesh": False, "tile": 256}


@pytest.fixture(scope="module")
def site(stack: Stack, tmp_path_factory):
    q.configure(stack.settings())
    cloud = tmp_path_factory.mktemp("wall") / "wall.ply"
    seeded = seed_projection_input(stack, cloud, write_wall(cloud, length=4.0, height=1.0,
                                                            step=0.04, seed=7))
    engine = make_engine(stack.database_url)
    yield seeded, engine, store_from_settings(stack.settings())
    engine.dispose()


def run_job(site, params: dict) -> Job:
    seeded, engine, _ = site
    with Session(engine, expire_on_commit=False) as session:
        job = create_job(session, team_id=seeded.team_id, kind="complete", params=params,
                         structure_id=seeded.structure_id, upload_id=seeded.upload_id)
        mark_enqueued(session, job.id, task_id=q.enqueue_job(job.id, "complete"))
        job_id = job.id

    def finished():
        with Session(engine, expire_on_commit=False) as session:
            j = session.get(Job, job_id, populate_existing=True)
            return j if j.state in ("succeeded", "failed", "cancelled") else None

    return wait_for(finished, timeout=400, interval=0.5, what=f"completion {job_id}")


def report_of(site, job: Job) -> tuple[dict, dict]:
    _, engine, store = site
    with Session(engine) as session:
        arts = {a.name: a for a in list_artifacts(session, job.id)}
    return json.loads(store.get_bytes(arts["report.json"].object_key)), arts


@pytest.mark.parametrize("params, says", [
    ({"method": "magic"}, "method: unknown method 'magic'; use one of model, telea, ns, "
                          "patchmatch, quilt."),
    ({"adapt_minutes": -1}, "adapt_minutes: the adaptation budget must be 0 or more minutes"),
    ({"guide_height": 12.0, "pixel_size": 0.04, "height_px": 64, "method": "telea"},
     "--height-px: the guide reaches 12.00 m but 64 rows of 0.04 m hold"),
])
def test_bad_choices_fail_the_job_with_the_cli_message(site, params, says):
    job = run_job(site, {**BASE, **params})
    assert job.state == "failed" and says in job.error and "\n" not in job.error


def test_a_classical_method_succeeds_and_reports_the_observed_share(site):
    job = run_job(site, {**BASE, "method": "telea", "adapt_minutes": 0})
    assert job.state == "succeeded", job.error
    report, arts = report_of(site, job)
    assert report["method"] == job.result["method"] == "telea"
    assert report["observed_share"] == job.result["observed_share"] > 0.3
    assert job.result["image_size"]["height_px"] == report["image_size"]["height_px"]
    assert report["model"] == "" and "model_ref" not in job.result
    assert "adapted-model.pt" not in arts


def test_the_evidence_gate_fails_the_job_and_keeps_the_share(site):
    job = run_job(site, {**BASE, "method": "telea", "min_observed": 0.99})
    assert job.state == "failed"
    assert job.error.startswith("min_observed: only ")
    assert "of the structure's faces below the guide were observed" in job.error
    assert job.result["observed_share"] < 0.99 and job.result["min_observed"] == 0.99


def test_site_adaptation_runs_in_the_job_and_is_reported(site):
    seeded, engine, store = site
    job = run_job(site, {**BASE, "adapt_minutes": 0.3})
    assert job.state == "succeeded", job.error
    report, arts = report_of(site, job)
    adaptation = report["adaptation"]
    assert adaptation == job.result["adaptation"]
    assert adaptation["budget_s"] == 18.0 and adaptation["seconds"] < 18.0 + 10.0
    assert {"adopted", "steps", "score_before", "score_after", "reason"} <= set(adaptation)
    with Session(engine) as session:
        row = session.query(ModelVersion).filter_by(job_id=job.id).one_or_none()
        if adaptation["adopted"]:  # the adapted weights: an artifact and a team candidate
            assert "adapted-model.pt" in arts and row is not None
            assert row.state == "candidate" and row.team_id == seeded.team_id
            assert row.manifest["source"] == "adaptation"
            assert adaptation["candidate_version_id"] == row.id
            assert store.get_bytes(row.checkpoint_key)[:2] == b"PK"
        else:
            assert row is None and "adapted-model.pt" not in arts


def test_the_next_structure_of_a_site_starts_from_its_adapted_weights(stack, tmp_path):
    """Weights a completion adapted to one structure are a second start for the next
    structure of the same site: the job scores both on the structure's held-out columns and
    begins from the better one; the trace names the model it began from."""
    from datetime import datetime

    import torch

    from pirqa import versions
    from pirqa.complete import default_model_path
    from pirqa.db import Structure
    from pirqa.io import write_cloud
    from pirqa.model import Generator, GeneratorConfig, load_generator, save_generator
    from pirqa.synth import make_structure

    eroded = make_structure("wall", seed=9310, height_m=1.6, n_points=80_000)
    cloud_path, fp = tmp_path / "wall.ply", eroded.footprint
    write_cloud(cloud_path, eroded.input)
    # time to score both starts: the second is scored only while 1.2 scorings are left of the
    # budget, and a fresh worker's first scoring took over 13 s at load 6 (half a minute was
    # too little)
    params = {**BASE, "guide_height": 1.6, "adapt_minutes": 1.0}
    seeded = seed_projection_input(stack, cloud_path, fp)
    engine, store = make_engine(stack.database_url), store_from_settings(stack.settings())
    here = (seeded, engine, store)
    shipped = load_generator(default_model_path())
    torch.manual_seed(3)
    broken = Generator(GeneratorConfig.named("tiny"))
    with torch.no_grad():  # a head far from zero: a residual of noise on every pixel
        for p in broken.parameters():
            p.add_(torch.randn_like(p) * 0.5)

    def put(generator, tag: str) -> tuple[str, bytes]:
        data = save_generator(generator)
        key = f"teams/{seeded.team_id}/models/{tag}/generator.pt"
        store.put_bytes(key, data, content_type="application/x-pirqa-generator")
        return key, data

    def register(generator, tag: str) -> str:
        """A candidate adapted by an earlier completion of another structure of the site."""
        key, data = put(generator, tag)
        with Session(engine, expire_on_commit=False) as session:
            other = Structure(team_id=seeded.team_id, site_id=seeded.site_id, name=tag,
                              footprint=fp)
            session.add(other)
            session.flush()
            earlier = create_job(session, team_id=seeded.team_id, kind="complete",
                                 params=BASE, structure_id=other.id,
                                 upload_id=seeded.upload_id)
            # ended, as that completion has: a job left queued is sent by the reconciler
            # and runs for real (a 3-minute adaptation ahead of the jobs under test, whose
            # own adapted weights would then be the site's newest)
            start_attempt(session, earlier.id, task_id=None)
            succeed(session, earlier.id)
            row = versions.register_adapted(
                session, team_id=seeded.team_id, name=tag, parent_id=None, job_id=earlier.id,
                checkpoint_key=key, checkpoint_sha256=versions.sha256_bytes(data),
                checkpoint_bytes=len(data), adaptation={})
            return row.id

    # 1. the team uses the shipped model; the site's earlier weights are worse here: kept
    register(broken, "broken-adapted")
    job = run_job(here, params)
    assert job.state == "succeeded", job.error
    adaptation = report_of(here, job)[0]["adaptation"]
    assert adaptation["start"] == "given"
    assert adaptation["start_scores"]["site"] > adaptation["start_scores"]["given"]
    assert job.result["model_ref"] == versions.shipped_ref(default_model_path())

    # 2. the team's active version is worse here than the site's newest adapted weights
    key, data = put(broken, "broken-active")
    with Session(engine) as session:
        session.add(ModelVersion(team_id=seeded.team_id, name="worse active", state="active",
                                 checkpoint_key=key, manifest={}, metrics={},
                                 promoted_at=datetime.now(UTC)))
        session.commit()
    site_id = register(shipped, "site-adapted")
    job = run_job(here, params)
    assert job.state == "succeeded", job.error
    adaptation = report_of(here, job)[0]["adaptation"]
    assert adaptation["start"] == "site", adaptation
    assert adaptation["start_scores"]["site"] < adaptation["start_scores"]["given"]
    assert job.result["model_ref"] == site_id and job.model_version_id == site_id
    engine.dispose()
