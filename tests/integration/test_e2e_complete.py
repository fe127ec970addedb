"""End to end over HTTP: upload -> ``complete`` on a real inference worker -> artifacts.

Real PostgreSQL, Redis, SeaweedFS and Celery worker processes (the ``stack`` fixture); the
job uses the model shipped with Pirqa.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_services import Stack

from pirqa.client import PirqaClient

pytestmark = pytest.mark.integration


def admin(stack: Stack, *args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", *args], env=stack.env,
                         capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_complete_a_wall_over_http(stack: Stack, live_api: str, tmp_path: Path) -> None:
    from pirqa.io import read_cloud, write_cloud
    from pirqa.mcop import load_mcop
    from pirqa.mesh import read_glb_json
    from pirqa.synth import make_structure

    team = f"complete-{tmp_path.name[-12:]}"
    admin(stack, "create-team", team)
    key = admin(stack, "create-key", "--team", team, "--role", "member")
    sample = make_structure("wall", seed=9201, n_points=60_000, height_m=2.0)
    cloud_path = tmp_path / "input.ply"
    write_cloud(cloud_path, sample.input)
    with PirqaClient(live_api, key) as api:
        site = api.create_site("Mawchu Llacta (synthetic)", "EPSG:32718")
        structure = api.create_structure(site["id"], "wall A", sample.footprint,
                                         expected_height_m=2.0)
        upload = api.upload_file(cloud_path)
        job = api.submit_job("complete", structure["id"], upload["id"],
                             {"guide_height": 2.0, "mesh_depth": 7, "tile": 256,
                              "adapt_minutes": 0})
        seen: list[tuple[str, float]] = []
        final = api.wait_job(job["id"], timeout=600, poll=0.5,
                             on_update=lambda j: seen.append((j["stage"], j["progress"])))
        assert final["state"] == "succeeded", final["error"]
        assert final["progress"] == 1.0
        progress = [p for _, p in seen]
        assert progress == sorted(progress)
        # the long stages are seen by a 0.5 s poll; "model" takes milliseconds once the worker
        # holds the model from an earlier job, so a poll may miss it
        assert {"complete", "store"} <= {s for s, _ in seen if s}
        arts = {a["name"]: a for a in api.artifacts(job["id"])}
        assert {"completed.ply", "completed.laz", "mesh.ply", "mesh.glb", "input.mcop.npz",
                "output.mcop.npz", "before_after.png", "report.json"} <= set(arts)
        assert arts["mesh.glb"]["content_type"] == "model/gltf-binary"
        for name in ("completed.ply", "completed.laz", "mesh.glb", "output.mcop.npz",
                     "report.json"):
            api.download(arts[name], tmp_path / "out" / name)
    out = tmp_path / "out"
    done = read_cloud(out / "completed.ply")
    flags = done.extra["synthesised"].astype(bool)
    observed = done.world()[~flags]
    # every observed point comes back unchanged (PLY stores doubles), in the same order
    original = read_cloud(cloud_path).world()
    assert len(observed) == len(original)
    assert np.abs(observed - original).max() < 1e-6
    assert flags.sum() > 0
    laz = read_cloud(out / "completed.laz")
    assert len(laz) == len(done) and laz.crs is not None
    assert np.array_equal(laz.extra["synthesised"].astype(bool), flags)
    gltf = read_glb_json(out / "mesh.glb")
    assert "_SYNTHESISED" in gltf["meshes"][0]["primitives"][0]["attributes"]
    report = json.loads((out / "report.json").read_text())
    assert report["points_synthesised"] == int(flags.sum())
    # the trace: no model of its own, so the shipped one, named by its checksum, in the job
    # and in the report
    from pirqa.complete import default_model_path
    from pirqa.versions import shipped_ref

    assert report["model_ref"] == final["result"]["model_ref"] == shipped_ref(
        default_model_path())
    assert final["model_version_id"] is None
    assert report["mesh_faces"] > 1000 and report["mesh_synthesised_vertices"] > 0
    image = load_mcop(io.BytesIO((out / "output.mcop.npz").read_bytes()))
    assert image.mask.all() and np.isfinite(image.depth).all()
