"""The top-down preview the projector renders at commit, over HTTP on the real stack
(``pirqa serve``, Celery workers, PostgreSQL, Redis, SeaweedFS): a LAZ survey gets an image
placed on the ground; a COPC survey is read by range requests; a file
that is not a cloud is reported; a footprint off the cloud is a 422 at the structure and at the
job."""

from __future__ import annotations

import io
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fixtures_services import Stack, member_key

from pirqa.client import PirqaClient

pytestmark = [pytest.mark.integration]
GRASS = (30, 160, 40)  # the ground's colour: no stone of the synthetic wall is this green


def team_key(stack: Stack, tmp_path: Path) -> str:
    return member_key(stack, f"pv-{tmp_path.name[-12:]}")


def wait_preview(http: httpx.Client, upload_id: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = http.get(f"/v1/uploads/{upload_id}/preview")
        assert r.status_code == 200, r.text
        if r.json()["state"] != "pending":
            return r.json()
        time.sleep(0.2)
    raise AssertionError(f"the preview of {upload_id} stayed pending for {timeout} s")


@pytest.fixture(scope="module")
def survey(tmp_path_factory) -> dict:
    """A wall on open ground, as LAZ (its footprint is the truth's)."""
    from pirqa.cloud import PointCloud
    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    work = tmp_path_factory.mktemp("survey")
    sample = make_structure("wall", 3, n_points=80_000, height_m=2.0)
    wall = sample.input.world()
    lo, hi = wall.min(axis=0), wall.max(axis=0)
    rng = np.random.default_rng(0)
    n = 60_000
    ground = np.column_stack([rng.uniform(lo[0] - 6, hi[0] + 6, n),
                              rng.uniform(lo[1] - 6, hi[1] + 6, n),
                              np.full(n, lo[2]) + rng.normal(0, 0.01, n)])
    world = np.concatenate([wall, ground])
    colors = np.concatenate([sample.input.colors, np.tile(np.float32(GRASS) / 255, (n, 1))])
    cloud = PointCloud.from_world(world, colors=colors, crs="EPSG:32718")
    path = work / "survey.laz"
    write_cloud(path, cloud)
    return {"path": path, "footprint": sample.footprint, "lo": world.min(axis=0),
            "hi": world.max(axis=0), "count": len(world), "wall_lo": lo, "wall_hi": hi}


def test_a_laz_survey_gets_a_georeferenced_top_down_view(stack: Stack, live_api: str,
                                                          survey: dict, tmp_path: Path) -> None:
    from PIL import Image

    key = team_key(stack, tmp_path)
    with PirqaClient(live_api, key) as api:
        upload = api.upload_file(survey["path"])
        assert upload["preview_state"] == "pending"
        preview = wait_preview(api.http, upload["id"])
        assert preview["state"] == "ready", preview["error"]
        assert preview["points"] == preview["points_drawn"] == survey["count"]
        np.testing.assert_allclose(preview["cloud_bounds"],
                                   [*survey["lo"][:2], *survey["hi"][:2]], atol=2e-3)
        # at most 1024 pixels a side, and cells that hold two points on average (this small
        # survey is sparse: its cells are larger than 1/1024 of its side)
        side = max(survey["hi"][0] - survey["lo"][0], survey["hi"][1] - survey["lo"][1])
        assert max(preview["width"], preview["height"]) <= 1024
        assert preview["cell_size"] >= side / 1024
        x0, y0, x1, y1 = preview["extent"]
        cell = preview["cell_size"]
        assert (x1 - x0, y1 - y0) == pytest.approx((preview["width"] * cell,
                                                    preview["height"] * cell))
        r = api.http.get(preview["image_url"])
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        image = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGBA"))
        assert image.shape == (preview["height"], preview["width"], 4)
        # along the wall's centre line the cells show its top (higher than the ground) as
        # captured, not the grass: the view places the wall where its footprint is
        line = np.array(survey["footprint"]["features"][0]["geometry"]["coordinates"])
        stops = np.concatenate([line, (line[1:] + line[:-1]) / 2])
        for x, y in stops:
            col, row = int((x - x0) / cell), int((y1 - y) / cell)
            patch = image[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3]
            assert (patch[..., 3] == 255).all()
            assert (np.abs(patch[..., :3].astype(int) - GRASS).max(axis=-1) > 30).any(), patch
        # and around it, the grass, with few holes
        filled = image[..., 3] == 255
        grass = (np.abs(image[..., :3].astype(int) - GRASS).max(axis=-1) <= 2) & filled
        assert filled.mean() > 0.8 and grass.sum() > 0.5 * filled.sum(), (filled.mean(),
                                                                          grass.sum())
        listed = {u["id"]: u for u in api.uploads()}
        assert listed[upload["id"]]["preview_state"] == "ready"


def test_a_footprint_off_the_cloud_is_refused_at_the_structure_and_the_job(
        stack: Stack, live_api: str, survey: dict, tmp_path: Path) -> None:
    key = team_key(stack, tmp_path)
    with PirqaClient(live_api, key) as api:
        upload = api.upload_file(survey["path"])
        assert wait_preview(api.http, upload["id"])["state"] == "ready"
        site = api.create_site("Mawchu Llacta", "EPSG:32718")
        inside = survey["footprint"]
        coords = inside["features"][0]["geometry"]["coordinates"]
        far = {"type": "FeatureCollection", "features": [{
            "type": "Feature", "properties": {},
            "geometry": {"type": "LineString", "coordinates": [[x + 5000.0, y] for x, y in
                                                               coords]}}]}
        r = api.http.post(f"/v1/sites/{site['id']}/structures",
                          json={"name": "far wall", "footprint": far, "upload_id": upload["id"]})
        assert r.status_code == 422, r.text
        error = r.json()["error"]
        assert error["code"] == "footprint_outside_cloud"
        assert f"{len(coords)} of its {len(coords)} vertices" in error["message"]
        assert "survey.laz" in error["message"]
        ok = api.http.post(f"/v1/sites/{site['id']}/structures",
                           json={"name": "wall A", "footprint": inside,
                                 "upload_id": upload["id"]})
        assert ok.status_code == 201, ok.text
        # drawn without naming the upload, the structure is made; the job is refused
        loose = api.create_structure(site["id"], "far wall", far)
        r = api.http.post("/v1/jobs", json={"kind": "project", "structure_id": loose["id"],
                                            "upload_id": upload["id"]})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "footprint_outside_cloud"
        assert api.jobs() == []
        r = api.http.post(f"/v1/sites/{site['id']}/structures",
                          json={"name": "x", "footprint": inside, "upload_id": "nope"})
        assert r.status_code == 404, r.text


def test_a_file_that_is_not_a_cloud_is_reported_on_its_preview(stack: Stack, live_api: str,
                                                               tmp_path: Path) -> None:
    key = team_key(stack, tmp_path)
    notes = tmp_path / "notes.laz"
    notes.write_text("field notes of 12 May, not a cloud\n" * 20)
    with PirqaClient(live_api, key) as api:
        upload = api.upload_file(notes)
        preview = wait_preview(api.http, upload["id"])
        assert preview["state"] == "failed"
        assert preview["error"] == "not a LAS/LAZ file (it does not start with 'LASF')"
        assert preview["image_url"] is None
        r = api.http.get(f"/v1/uploads/{upload['id']}/preview.png")
        assert r.status_code == 409
        assert "not a LAS/LAZ file" in r.json()["error"]["message"]
        row = api.http.get(f"/v1/uploads/{upload['id']}").json()
        assert row["preview_state"] == "failed" and "LASF" in row["preview_error"]


def test_a_copc_survey_is_drawn_by_range_requests(stack: Stack, live_api: str,
                                                       tmp_path: Path) -> None:
    from pirqa.cloud import PointCloud
    from pirqa.io import copc, write_cloud

    rng = np.random.default_rng(2)
    n = 400_000
    world = np.column_stack([rng.uniform(0, 300, n), rng.uniform(0, 200, n),
                             rng.uniform(0, 2, n)]) + [500_000.0, 8_500_000.0, 3_400.0]
    source = tmp_path / "site.laz"
    write_cloud(source, PointCloud.from_world(world, colors=np.full((n, 3), 0.5, np.float32),
                                              crs="EPSG:32718"))
    target = tmp_path / "site.copc.laz"
    copc.index_copc(source, target, node_points=4_000)
    key = team_key(stack, tmp_path)
    with PirqaClient(live_api, key) as api:
        upload = api.upload_file(target)
        preview = wait_preview(api.http, upload["id"])
        assert preview["state"] == "ready", preview["error"]
        assert preview["points"] == n and 0 < preview["points_drawn"] <= n
        np.testing.assert_allclose(preview["cloud_bounds"],
                                   [*world.min(axis=0)[:2], *world.max(axis=0)[:2]], atol=2e-3)
        # (that a big survey's deep levels are not fetched: tests/unit/test_topdown.py)
        assert preview["crs"] and ("32718" in preview["crs"] or "UTM" in preview["crs"])
