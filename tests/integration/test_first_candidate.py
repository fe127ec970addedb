"""A team's first good candidate is promoted, and the completions after it name it.

Over the API, on the real stack (``pirqa serve``, PostgreSQL, SeaweedFS, Redis, the projection,
training and inference workers): a team uploads two synthetic towers it surveyed (``pirqa
synth`` seeds 9500 and 9501, never used for the shipped model), projects them into 256-row
MCOP images and submits a ``train`` job with the default ``init_from: active``. The team has
no model of its own, so the job fine-tunes what its completions use now, the shipped model,
on the first three quarters of each image's columns (recipe ``ours_cpu_warmup``, the one the
shipped model's last 500 steps were trained with, 96 steps of batch 4). The gate judges the
candidate on 48 held-out cases of the last quarter against the shipped model and OpenCV Telea
and promotes it only because it wins against both (paired bootstrap interval above zero); the
decision and its numbers are on the version. A ``complete`` job submitted afterwards, without
naming a model, runs with it and names it.

Measured first (``bench/first_candidate_bench.py``, the same images and settings by direct
calls; BENCHMARKS.md), for the model shipped since 2026-12-21 (step 1300): seed 0 with 96
steps wins against the shipped model by +0.018 [+0.010, +0.027] on 48 cases (+0.016 [+0.004,
+0.028] on 16); with 48 steps by +0.011 [+0.005, +0.018] (48 cases; not on 16). The default
recipe ``ours_cpu`` with 48 steps, which won against the step-800 model, no longer does:
+0.002 [-0.004, +0.009]. For the model shipped since the tenth session (``pirqa-tiny-course``,
course quilting's colour and the step-1300 depth residual; only the depth is fine-tuned): seed
0 with 96 steps wins by +0.016 [+0.006, +0.025] against it and +0.035 [+0.018, +0.053]
against Telea on 48 cases.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest
from fixtures_services import Stack

from pirqa.client import PirqaClient

pytestmark = pytest.mark.integration

# seed -> the pixel size that puts each tower's guide in 256 rows (what project_cloud chooses
# for height_px 256; a project job's pixel size defaults to 2 cm)
TOWERS = {9500: 0.021, 9501: 0.023}
# 48 held-out cases rather than the minimum 16: the same gain, measured with the margin that
# a change of recipe or protocol should not erase (see the module docstring)
TRAIN = {"method": "ours_cpu_warmup", "steps": 96, "batch_size": 4, "checkpoint_every": 48,
         "seed": 0, "eval_windows": 48}


def _write_tower(path: Path, seed: int) -> dict:
    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    sample = make_structure("tower", seed=seed)
    write_cloud(path, sample.input)
    return sample.footprint


def test_a_teams_first_good_candidate_is_promoted_and_named_by_completions(
        stack: Stack, live_api: str, tmp_path: Path) -> None:
    from pirqa import versions
    from pirqa.commands.admin import create_key, create_team
    from pirqa.complete import default_model_path

    _, team = create_team(stack.database_url, f"first-{uuid.uuid4().hex[:8]}")
    key = create_key(stack.database_url, team=team, role="member")[1]
    with PirqaClient(live_api, key, timeout=60) as api:
        assert list(api.pages("/v1/models")) == []  # nothing of its own yet
        site = api.create_site("Tower field", "EPSG:32718")
        structures = []
        for seed, pixel in TOWERS.items():
            cloud = tmp_path / f"tower{seed}.ply"
            footprint = _write_tower(cloud, seed)
            structure = api.create_structure(site["id"], f"tower {seed}", footprint)
            upload = api.upload_file(cloud)
            structures.append((structure["id"], upload["id"], pixel))
        projections = [api.submit_job("project", s, u, {"height_px": 256, "pixel_size": p})["id"]
                       for s, u, p in structures]
        for job_id in projections:
            job = api.wait_job(job_id, timeout=180, poll=0.5)
            assert job["state"] == "succeeded", job["error"]

        r = api.http.post("/v1/jobs", json={"kind": "train", "params": TRAIN})
        assert r.status_code == 202, r.text
        train = api.wait_job(r.json()["id"], timeout=900, poll=1.0)
        assert train["state"] == "succeeded", train["error"]

        models = list(api.pages("/v1/models"))
        assert len(models) == 1
        version = models[0]
        assert version["job_id"] == train["id"]
        assert version["state"] == "active", json.dumps(
            {k: version[k] for k in ("manifest", "metrics")}, indent=1)[-6000:]
        # it fine-tuned the shipped model, on these two images
        manifest = version["manifest"]
        assert manifest["init_from"] == versions.shipped_ref(default_model_path())
        assert sorted(i["id"] for i in manifest["images"]) == sorted(projections)
        assert manifest["height"] == 256 and manifest["held_out"]["fraction"] == 0.25
        # the gate's decision and its numbers are kept on the version
        metrics = version["metrics"]
        gate = metrics["gate"]
        assert gate["promote"] is True and metrics["decision"] == "promoted"
        assert gate["n_windows"] == TRAIN["eval_windows"]
        compared = {c["reference"]: c for c in gate["comparisons"]}
        assert set(compared) == {"shipped", "telea"}  # no active version of its own before
        for c in compared.values():
            assert c["wins"] and 0.0 < c["ci_low"] <= c["mean_diff"] <= c["ci_high"], c
            assert c["candidate_mean"] < c["reference_mean"]
            assert c["n_windows"] == gate["n_windows"]
            assert len(metrics["case_scores"][c["reference"]]) == gate["n_windows"]
        assert metrics["training"]["steps"] == TRAIN["steps"]

        # a completion that names no model runs with the new version, and says so
        structure_id, upload_id, pixel = structures[0]
        job = api.submit_job("complete", structure_id, upload_id,
                             {"height_px": 256, "pixel_size": pixel, "mesh": False,
                              "adapt_minutes": 0})
        done = api.wait_job(job["id"], timeout=300, poll=0.5)
        assert done["state"] == "succeeded", done["error"]
        assert done["model_version_id"] == version["id"]
        assert done["result"]["model_ref"] == version["id"]
        report = next(a for a in api.artifacts(job["id"]) if a["name"] == "report.json")
        path = api.download(report, tmp_path / "report.json")
        assert json.loads(path.read_text())["model_ref"] == version["id"]
