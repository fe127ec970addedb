"""End to end over HTTP: ``pirqa serve`` + Celery workers + PostgreSQL + Redis + SeaweedFS.

team and key (admin CLI) -> site -> structure -> upload in parts -> commit -> submit ``project``
-> the projection worker runs it -> ``succeeded`` with progress 1 -> the MCOP file and the
previews download through their presigned URLs and parse.
"""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fixtures_services import Stack, write_wall

pytestmark = pytest.mark.integration


def admin(stack: Stack, *args: str) -> str:
    """Run ``pirqa admin ...`` against the stack's database; return the last line printed."""
    out = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", *args], env=stack.env,
                         capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip().splitlines()[-1]


def upload_in_parts(client: httpx.Client, path: Path) -> dict:
    data = path.read_bytes()
    r = client.post("/v1/uploads", json={"filename": path.name, "size_bytes": len(data),
                                         "sha256": hashlib.sha256(data).hexdigest()})
    assert r.status_code == 201, r.text
    up = r.json()
    size = up["part_size"]
    parts = range(1, -(-len(data) // size) + 1)
    assert len(parts) >= 2, "the test cloud should take several parts"
    for n in reversed(parts):  # any order; each part is retryable
        r = client.put(f"/v1/uploads/{up['id']}/parts/{n}",
                       content=data[(n - 1) * size:n * size])
        assert r.status_code == 200, r.text
    # a part sent again (a client retry after a lost answer) replaces itself
    r = client.put(f"/v1/uploads/{up['id']}/parts/1", content=data[:size])
    assert r.status_code == 200, r.text
    r = client.post(f"/v1/uploads/{up['id']}/commit")
    assert r.status_code == 200, r.text
    return r.json()


def poll(client: httpx.Client, job_id: str, timeout: float = 120.0) -> tuple[dict, list]:
    seen: list[tuple[str | None, float]] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = client.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        if not seen or seen[-1] != (job["stage"], job["progress"]):
            seen.append((job["stage"], job["progress"]))
        if job["state"] in ("succeeded", "failed", "cancelled"):
            return job, seen
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout} s; saw {seen}")


def test_project_a_wall_over_http(stack: Stack, live_api: str, tmp_path: Path) -> None:
    from PIL import Image

    from pirqa.mcop import load_mcop
    from pirqa.metrics import parse_exposition

    team = f"e2e-{tmp_path.name[-12:]}"
    admin(stack, "create-team", team)
    key = admin(stack, "create-key", "--team", team, "--role", "member")
    client = httpx.Client(base_url=live_api, headers={"Authorization": f"Bearer {key}"},
                          timeout=30)

    cloud = tmp_path / "wall.ply"
    footprint = write_wall(cloud, length=20.0, height=1.5, step=0.015)
    r = client.post("/v1/sites", json={"name": "Pikillaqta", "crs": "EPSG:32718"})
    assert r.status_code == 201, r.text
    site = r.json()
    r = client.post(f"/v1/sites/{site['id']}/structures",
                    json={"name": "wall 1", "footprint": footprint, "expected_height_m": 1.5})
    assert r.status_code == 201, r.text
    structure = r.json()
    upload = upload_in_parts(client, cloud)

    r = client.post("/v1/jobs", json={"kind": "project", "structure_id": structure["id"],
                                      "upload_id": upload["id"]},
                    headers={"Idempotency-Key": "e2e-" + upload["id"]})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert r.json()["state"] in ("queued", "running")

    job, seen = poll(client, job_id)
    assert job["state"] == "succeeded", job["error"]
    assert job["progress"] == 1.0 and job["error"] is None and job["attempts"] == 1
    progress = [p for _, p in seen]
    assert progress == sorted(progress)  # never goes backwards

    r = client.get(f"/v1/jobs/{job_id}/artifacts")
    assert r.status_code == 200, r.text
    arts = {a["name"]: a for a in r.json()["items"]}
    assert set(arts) == {"mcop.npz", "preview-color.png", "preview-depth.png",
                         "preview-mask.png", "preview-rotation.png"}
    raw = httpx.get(arts["mcop.npz"]["url"], timeout=30)
    assert raw.status_code == 200 and len(raw.content) == arts["mcop.npz"]["size_bytes"]
    image = load_mcop(io.BytesIO(raw.content))
    assert image.mask.mean() > 0.2  # a complete synthetic wall is mostly observed
    for name in ("preview-color.png", "preview-depth.png", "preview-mask.png",
                 "preview-rotation.png"):
        assert arts[name]["content_type"] == "image/png"
        png = Image.open(io.BytesIO(httpx.get(arts[name]["url"], timeout=30).content))
        assert png.size == (image.width, image.height)

    # the same submission again (same Idempotency-Key) is the same job, not a second run
    again = client.post("/v1/jobs", json={"kind": "project", "structure_id": structure["id"],
                                          "upload_id": upload["id"]},
                        headers={"Idempotency-Key": "e2e-" + upload["id"]})
    assert again.status_code in (200, 202) and again.json()["id"] == job_id

    text = httpx.get(live_api + "/metrics", timeout=10).text
    samples = parse_exposition(text)
    routes = {lab["route"] for lab, _ in samples["pirqa_http_requests_total"]}
    assert "/v1/jobs/{job_id}" in routes and "/v1/uploads/{upload_id}/parts/{n}" in routes
    assert not any(job_id in lab.get("route", "") for lab, _ in
                   samples["pirqa_http_requests_total"])
    submitted = {lab["kind"]: v for lab, v in samples["pirqa_jobs_submitted_total"]}
    assert submitted["project"] >= 1


def test_corrupt_cloud_over_http_fails_the_job_only(stack: Stack, live_api: str,
                                                    tmp_path: Path) -> None:
    team = f"bad-{tmp_path.name[-12:]}"
    admin(stack, "create-team", team)
    key = admin(stack, "create-key", "--team", team, "--role", "member")
    client = httpx.Client(base_url=live_api, headers={"Authorization": f"Bearer {key}"},
                          timeout=30)
    good = tmp_path / "good.ply"
    footprint = write_wall(good)
    bad = tmp_path / "scan.ply"
    bad.write_bytes(good.read_bytes()[:4000])
    site = client.post("/v1/sites", json={"name": "s", "crs": "EPSG:32718"}).json()
    structure = client.post(f"/v1/sites/{site['id']}/structures",
                            json={"name": "w", "footprint": footprint}).json()
    ids = {}
    for path in (bad, good):
        data = path.read_bytes()
        up = client.post("/v1/uploads", json={
            "filename": path.name, "size_bytes": len(data),
            "sha256": hashlib.sha256(data).hexdigest()}).json()
        assert client.put(f"/v1/uploads/{up['id']}/parts/1", content=data).status_code == 200
        assert client.post(f"/v1/uploads/{up['id']}/commit").status_code == 200
        r = client.post("/v1/jobs", json={"kind": "project", "structure_id": structure["id"],
                                          "upload_id": up["id"]})
        assert r.status_code == 202, r.text
        ids[path.name] = r.json()["id"]
    failed, _ = poll(client, ids["scan.ply"])
    assert failed["state"] == "failed" and failed["attempts"] == 1
    assert failed["error"].startswith("scan.ply: ") and "/tmp" not in failed["error"]
    assert client.get(f"/v1/jobs/{ids['scan.ply']}/artifacts").json()["items"] == []
    ok, _ = poll(client, ids["good.ply"])
    assert ok["state"] == "succeeded"
