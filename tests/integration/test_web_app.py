"""The web app in a real browser: Debian's Chromium driven by Playwright for Python, with
software WebGL (SwiftShader), against ``pirqa serve`` + Celery workers + PostgreSQL + Redis +
SeaweedFS (the session's ``stack`` and ``live_api``).

One team's whole path: a wrong key and then the right one; a site; a structure whose footprint
is drawn on the cloud's top-down view (and one dropped in as GeoJSON outside the cloud, which
is refused on the page); a file that is not a cloud (refused); an upload in two parts that
resumes a half-sent upload; a completion job whose progress arrives live; its page opened as a
deep link in a fresh browser; the 3D view's pixels, its provenance colours and the legend.
Screenshots are kept under out/web-test/ (not committed).
"""

from __future__ import annotations

import hashlib
import io
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fixtures_services import REPO, Stack, member_key, wait_for
from receivers import start_receiver

pytestmark = [pytest.mark.integration, pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
SHOTS = REPO / "out" / "web-test"
BACKGROUND = (0x15, 0x17, 0x1A)  # the viewer's clear colour
OBSERVED, RESTORED = (59, 125, 216), (232, 85, 43)  # viewer.js


def admin(stack: Stack, *args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "pirqa.cli", "admin", *args], env=stack.env,
                         capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip().splitlines()[-1]


def expect(locator):
    from playwright.sync_api import expect as _expect

    return _expect(locator)


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.exists():
        pytest.fail("the browser tests need Debian's chromium: apt-get install -y chromium "
                    "(scripts/install.sh does it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=[
            "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox",
            "--ignore-gpu-blocklist"])
        yield b
        b.close()


def new_page(browser, errors: list[str]):
    page = browser.new_context(viewport={"width": 1280, "height": 1000}).new_page()
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" and
            "401" not in m.text else None)
    return page


def shot(page, name: str) -> Path:
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path


def sign_in(page, key: str) -> None:
    page.fill("#api-key", key)
    page.click("button[type=submit]")
    page.wait_for_selector("#nav:not([hidden])")


def canvas_pixels(page, selector: str = "#viewer-canvas") -> np.ndarray:
    """The WebGL canvas's own pixels (its drawing buffer is preserved), as (n, 3) RGB."""
    import base64

    from PIL import Image

    url = page.evaluate(f"document.querySelector('{selector}').toDataURL('image/png')")
    png = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3).astype(int)


def near(pixels: np.ndarray, colour: tuple[int, int, int], tol: int = 40) -> float:
    return float((np.abs(pixels - np.array(colour)).max(axis=1) <= tol).mean())


def world_to_canvas(x: float, y: float, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    """Where the footprint editor draws world (x, y): topDown() in cloud.js, size 640."""
    span = max(hi[0] - lo[0], hi[1] - lo[1])
    return (x - lo[0]) / span * 640, (hi[1] - y) / span * 640


def test_a_team_restores_a_wall_in_the_browser(browser, stack: Stack, live_api: str,
                                               tmp_path: Path) -> None:
    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    team = f"web-{tmp_path.name[-12:]}"
    admin(stack, "create-team", team)
    key = admin(stack, "create-key", "--team", team, "--role", "member")
    sample = make_structure("wall", seed=9201, n_points=500_000, height_m=2.0)
    cloud_path = tmp_path / "survey.ply"
    write_cloud(cloud_path, sample.input)
    world = sample.input.world()
    lo, hi = world.min(axis=0), world.max(axis=0)
    not_a_cloud = tmp_path / "notes.ply"
    not_a_cloud.write_text("field notes, not a cloud\n")
    outside = tmp_path / "elsewhere.geojson"
    far = [[c[0] + 5000.0, c[1]] for c in sample.footprint["features"][0]["geometry"][
        "coordinates"]]
    outside.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {},
        "geometry": {"type": "LineString", "coordinates": far}}]}))

    errors: list[str] = []
    page = new_page(browser, errors)
    page.goto(live_api + "/")

    # a wrong key: a clear message, no way in
    page.fill("#api-key", "pq_" + "0" * 43)
    page.click("button[type=submit]")
    page.wait_for_selector("#flash:not([hidden])")
    assert "API key was not accepted" in page.inner_text("#flash")
    assert page.locator("#nav").is_hidden()
    sign_in(page, key)
    assert page.evaluate("sessionStorage.getItem('pirqa.key')") == key
    assert key not in page.url

    # a site, then a structure drawn on the cloud's top-down view
    page.fill("input[name=name]", "Mawchu Llacta")
    page.fill("input[name=crs]", "EPSG:32718")
    page.click("text=Create site")
    page.wait_for_selector("#cloud-file")
    site_id = page.url.rsplit("/", 1)[-1]
    page.set_input_files("#cloud-file", str(not_a_cloud))
    page.wait_for_selector("#flash:not([hidden])")
    assert "is not a point cloud" in page.inner_text("#flash")
    page.set_input_files("#cloud-file", str(cloud_path))
    expect(page.locator("#draw-status")).to_contain_text("Click to draw", timeout=60_000)
    # a footprint dropped in far away from the cloud is refused with the cloud's extent
    data = page.evaluate_handle("""(text) => { const dt = new DataTransfer();
        dt.items.add(new File([text], 'elsewhere.geojson', {type: 'application/geo+json'}));
        return dt; }""", outside.read_text())
    page.dispatch_event("#geojson-drop", "drop", {"dataTransfer": data})
    page.fill("#structure-name", "far wall")
    page.click("text=Create structure")
    page.wait_for_selector("#flash:not([hidden])")
    assert "outside the cloud" in page.inner_text("#flash")
    page.click("text=Clear drawing")
    canvas = page.locator("#draw").bounding_box()
    scale = canvas["width"] / page.eval_on_selector("#draw", "c => c.width")  # shown larger
    for x, y in sample.footprint["features"][0]["geometry"]["coordinates"]:
        cx, cy = world_to_canvas(x, y, lo, hi)
        page.mouse.click(canvas["x"] + cx * scale, canvas["y"] + cy * scale)
    assert page.inner_text("#draw-status") == "Footprint ready."
    page.fill("#structure-name", "wall A")
    page.fill("#structure-height", "2.0")
    shot(page, "1-structure-drawn")
    page.click("text=Create structure")
    page.wait_for_selector("#structures td:text('wall A')")
    with httpx.Client(base_url=live_api, headers={"Authorization": f"Bearer {key}"},
                      timeout=30) as api:
        (structure,) = api.get(f"/v1/sites/{site_id}/structures").json()["items"]
        drawn = np.array(structure["footprint"]["features"][0]["geometry"]["coordinates"])
        truth = np.array(sample.footprint["features"][0]["geometry"]["coordinates"])
        span = max(hi[0] - lo[0], hi[1] - lo[1])
        assert np.abs(drawn - truth).max() < 2 * span / 640  # within two pixels of the view

        # a half-sent upload of the same file (part 1 of 2 only), left by an earlier tab
        data_bytes = cloud_path.read_bytes()
        r = api.post("/v1/uploads", json={"filename": cloud_path.name,
                                          "size_bytes": len(data_bytes),
                                          "sha256": hashlib.sha256(data_bytes).hexdigest()})
        half = r.json()
        assert half["part_count"] >= 2, "the test cloud should take several parts"
        r = api.put(f"/v1/uploads/{half['id']}/parts/1", content=data_bytes[:half["part_size"]])
        assert r.status_code == 200, r.text

    # uploads: a non-cloud file is refused before any byte goes, the cloud resumes
    page.click("nav >> text=Uploads")
    page.set_input_files("#upload-file", str(not_a_cloud))
    page.click("#upload-start")
    expect(page.locator("#flash")).to_contain_text("is not a point cloud")
    mtime_ms = int(cloud_path.stat().st_mtime * 1000)
    page.evaluate("([k, v]) => localStorage.setItem(k, v)",
                  [f"pirqa.upload:{cloud_path.name}:{len(data_bytes)}:{mtime_ms}", half["id"]])
    page.set_input_files("#upload-file", str(cloud_path))
    page.click("#upload-start")
    expect(page.locator("#upload-stage")).to_have_text(
        "Uploaded (resumed: 1 of 2 parts were already sent).", timeout=120_000)
    assert page.eval_on_selector("#upload-progress", "e => e.value") == 1
    expect(page.locator("#uploads")).to_contain_text("committed")
    shot(page, "2-uploaded")

    # a webhook for the team's job ends, added in the app; a real receiver on loopback
    base, posts, stop_receiver = start_receiver()
    hook_url = base + "/pirqa"
    page.click("nav >> text=Webhooks")
    page.fill("#webhook-url", hook_url)
    page.click("text=Add webhook")
    expect(page.locator("#flash")).to_contain_text("signing secret (shown only now): whsec_")
    secret = page.inner_text("#flash").rsplit(" ", 1)[-1]

    # a completion job, followed live on its page
    page.click("nav >> text=Jobs")
    page.wait_for_selector("#job-submit")
    page.select_option("#job-kind", "complete")
    page.select_option("#job-upload", half["id"])
    # a coarse image and mesh keep the job short on a loaded two-core machine (the stack
    # declares a worker lost after 4 s without a heartbeat)
    page.fill("#job-params", json.dumps({"guide_height": 2.0, "mesh_depth": 6, "tile": 256,
                                         "pixel_size": 0.04, "adapt_minutes": 0.1}))
    page.click("#job-submit")
    page.wait_for_url("**/jobs/*")
    job_id = page.url.rsplit("/", 1)[-1]
    seen: list[float] = []
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        state = page.get_attribute("#job .state", "data-state")
        value = page.eval_on_selector("#job progress", "e => e.value")
        if not seen or seen[-1] != value:
            seen.append(value)
        if state in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.1)
    assert state == "succeeded", page.inner_text("#job")
    assert seen == sorted(seen) and seen[-1] == 1
    assert any(0 < v < 1 for v in seen), f"no progress between 0 and 1 was shown: {seen}"

    # the result: a 3D view that is not blank, in both colourings, with the legend
    expect(page.locator("#viewer-status")).to_contain_text("points", timeout=120_000)
    shot(page, "3-result")
    legend = page.inner_text("#legend")
    assert "observed" in legend and "restored (synthesised)" in legend
    time.sleep(0.5)
    pixels = canvas_pixels(page)
    drawn_share = 1 - near(pixels, BACKGROUND, tol=12)
    assert near(pixels, BACKGROUND, tol=12) > 0.3, ("the viewer did not clear its canvas",
                                                    errors)
    # the whole wall is in view, small: a few thousand pixels of a blank-or-not canvas
    assert drawn_share > 0.005, f"the 3D view is blank ({drawn_share:.4f} of pixels drawn)"
    page.select_option("#colour-mode", "provenance")
    time.sleep(0.5)
    pixels = canvas_pixels(page)
    shot(page, "3-result-provenance")
    assert near(pixels, OBSERVED) > 0.002 and near(pixels, RESTORED) > 0.0005, (
        near(pixels, OBSERVED), near(pixels, RESTORED), errors)
    page.wait_for_selector("#show-mesh:not([disabled])", timeout=60_000)
    page.check("#show-mesh")
    time.sleep(0.5)
    assert 1 - near(canvas_pixels(page), BACKGROUND, tol=12) > 0.005  # the mesh is drawn
    assert page.locator("#mcop-slider").count() == 1
    assert "observed share of the faces" in page.inner_text("#report")
    assert "completed.laz" in page.inner_text("#downloads")
    frames = page.evaluate("window.pirqaViewer.measure(10)")
    print(f"\nresult page frame time (software WebGL, {page.inner_text('#viewer-status')}): "
          f"median {statistics.median(frames):.1f} ms")

    # the job's page is a deep link: a fresh browser signs in and lands on it
    other = new_page(browser, errors)
    other.goto(f"{live_api}/jobs/{job_id}")
    sign_in(other, key)
    other.wait_for_selector(f"#job :text('{job_id}')")
    assert other.get_attribute("#job .state", "data-state") == "succeeded"
    other.wait_for_selector("#legend")
    shot(other, "4-deep-link")

    # the webhook got the job's end, signed; the app lists the delivery
    from services.api.webhooks.service import SIGNATURE_HEADER, verify

    deadline = time.monotonic() + 60
    def received():
        return [(h, json.loads(raw), raw) for _path, h, raw in posts]

    while not any(b["job"]["id"] == job_id for _h, b, _raw in received()) and \
            time.monotonic() < deadline:
        time.sleep(0.2)
    stop_receiver()
    (headers, body, raw), = [r for r in received() if r[1]["job"]["id"] == job_id]
    assert body["event"] == "job.succeeded"
    assert verify(secret, headers[SIGNATURE_HEADER], raw, now=int(time.time()))
    other.click("nav >> text=Webhooks")
    expect(other.locator(f"[data-webhook] >> text={job_id[:8]}")).to_be_visible()
    expect(other.locator("[data-webhook]")).to_contain_text("delivered")
    assert not errors, errors


def test_a_footprint_is_drawn_on_a_laz_surveys_preview(browser, stack: Stack, live_api: str,
                                                       tmp_path: Path) -> None:
    """LAS/LAZ, which the browser cannot decode: the upload's top-down view comes from the
    projector; a file that looks like LAS but is not a cloud is told on the uploads page; the
    footprint drawn on the view lands where the wall is, and the API checked it."""
    from PIL import Image

    from pirqa.client import PirqaClient
    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    key = member_key(stack, f"webpv-{tmp_path.name[-12:]}")
    sample = make_structure("wall", seed=9202, n_points=150_000, height_m=2.0)
    survey = tmp_path / "survey.laz"
    write_cloud(survey, sample.input)
    fake = tmp_path / "broken.las"
    fake.write_bytes(b"LASF" + b"not a cloud at all " * 40)

    errors: list[str] = []
    page = new_page(browser, errors)
    page.goto(live_api + "/")
    sign_in(page, key)
    # a file that passes the browser's look at its first bytes: the projector's reader says why
    page.click("nav >> text=Uploads")
    page.set_input_files("#upload-file", str(fake))
    page.click("#upload-start")
    expect(page.locator("#flash")).to_contain_text("broken.las could not be read as a point "
                                                   "cloud: truncated", timeout=120_000)
    expect(page.locator("#uploads .preview")).to_contain_text("not a readable cloud")

    with PirqaClient(live_api, key) as api:
        site = api.create_site("Mawchu Llacta", "EPSG:32718")
        upload = api.upload_file(survey)
    page.goto(f"{live_api}/sites/{site['id']}")
    # the newest readable upload is chosen, its view fetched with the key, drawn on
    expect(page.locator("#draw-status")).to_contain_text("Click to draw", timeout=120_000)
    assert page.input_value("#survey") == upload["id"]
    with PirqaClient(live_api, key) as api:
        preview = api.http.get(f"/v1/uploads/{upload['id']}/preview").json()
    assert page.eval_on_selector("#draw", "c => [c.width, c.height]") == [preview["width"],
                                                                          preview["height"]]
    page.locator("#draw").scroll_into_view_if_needed()  # the clicks land in the viewport
    canvas = page.locator("#draw").bounding_box()
    scale = canvas["width"] / preview["width"]
    x0, y1, cell = preview["extent"][0], preview["extent"][3], preview["cell_size"]
    truth = np.array(sample.footprint["features"][0]["geometry"]["coordinates"])
    for x, y in truth:
        page.mouse.click(canvas["x"] + (x - x0) / cell * scale,
                         canvas["y"] + (y1 - y) / cell * scale)
    assert page.inner_text("#draw-status") == "Footprint ready."
    # the view is the wall's: the canvas pixels under the clicks are not blank
    import base64

    url = page.evaluate("document.querySelector('#draw').toDataURL('image/png')")
    drawn = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))
                       .convert("RGB")).astype(int)
    assert (np.abs(drawn - np.array([0x22, 0x22, 0x22])).max(axis=-1) > 10).mean() > 0.05
    page.fill("#structure-name", "wall A")
    shot(page, "6-drawn-on-preview")
    with page.expect_request(lambda r: r.url.endswith("/structures") and r.method == "POST") \
            as request:
        page.click("text=Create structure")
    assert json.loads(request.value.post_data)["upload_id"] == upload["id"]
    page.wait_for_selector("#structures td:text('wall A')")
    with PirqaClient(live_api, key) as api:
        (structure,) = api.structures(site["id"])
    got = np.array(structure["footprint"]["features"][0]["geometry"]["coordinates"])
    assert np.abs(got - truth).max() < 2 * cell  # within two pixels of the view

    # a footprint far off the view, dropped in: refused on the page with the cloud's extent
    far = [[x + 5000.0, y] for x, y in truth.tolist()]
    text = json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {}, "geometry": {"type": "LineString",
                                                          "coordinates": far}}]})
    data = page.evaluate_handle("""(text) => { const dt = new DataTransfer();
        dt.items.add(new File([text], 'elsewhere.geojson', {type: 'application/geo+json'}));
        return dt; }""", text)
    page.dispatch_event("#geojson-drop", "drop", {"dataTransfer": data})
    page.fill("#structure-name", "far wall")
    page.click("text=Create structure")
    expect(page.locator("#flash")).to_contain_text("The footprint lies outside the cloud")
    # made elsewhere (over the API, without naming the upload), the same structure's job is
    # refused by the API at submission, and the page says why
    with PirqaClient(live_api, key) as api:
        loose = api.create_structure(site["id"], "far wall", json.loads(text))
    page.click("nav >> text=Jobs")
    page.wait_for_selector("#job-submit")
    page.select_option("#job-kind", "project")
    page.select_option("#job-structure", loose["id"])
    page.select_option("#job-upload", upload["id"])
    page.click("#job-submit")
    expect(page.locator("#flash")).to_contain_text(
        f"the footprint lies outside the cloud of survey.laz: {len(truth)} of its {len(truth)} "
        "vertices are beyond its extent")
    shot(page, "7-job-off-the-cloud")
    # the browser logs the refused request itself; nothing else went wrong
    refused = [e for e in errors if "status of 422" in e]
    assert len(refused) == 1 and len(errors) == 1, errors


def big_wall(n: int, seed: int = 0):
    """``n`` points on the two faces of a 40 m wall, the upper fifth flagged synthesised."""
    from pirqa.cloud import PointCloud

    rng = np.random.default_rng(seed)
    s = rng.uniform(0, 40, n)
    z = rng.uniform(0, 3, n)
    side = np.where(rng.random(n) < 0.5, -0.3, 0.3)
    xyz = np.column_stack([s, side + rng.normal(0, 0.01, n), z]).astype(np.float32)
    colors = np.column_stack([0.55 + 0.1 * np.sin(s), 0.45 + 0.05 * z, 0.35 + 0 * s])
    flags = (z > 2.4).astype(np.uint8)
    return PointCloud(xyz=xyz, origin=np.array([707000.0, 8514000.0, 3500.0]),
                      colors=np.clip(colors, 0, 1), crs="EPSG:32718",
                      extra={"synthesised": flags})


@pytest.fixture(scope="module")
def millions(tmp_path_factory: pytest.TempPathFactory):
    """``get(n_points, form)``: the completed cloud of :func:`big_wall`, made once for the
    module (the same points in both forms) and written once per form, as ``completed.ply``
    or as the inferencer writes it, ``completed.copc.laz`` (LAZ, indexed)."""
    from pirqa.io import write_cloud
    from pirqa.io.copc import index_copc

    folder = tmp_path_factory.mktemp("millions")
    clouds: dict = {}
    files: dict = {}

    def get(n_points: int, form: str) -> Path:
        if (n_points, form) not in files:
            cloud = clouds.setdefault(n_points, big_wall(n_points))
            if form == "ply":
                path = folder / f"{n_points}-completed.ply"
                write_cloud(path, cloud)
            else:
                laz = folder / f"{n_points}-completed.laz"
                write_cloud(laz, cloud)
                path = folder / f"{n_points}-completed.copc.laz"
                index_copc(laz, path)
                laz.unlink()
            files[(n_points, form)] = path
        return files[(n_points, form)]

    return get


@pytest.fixture(scope="module")
def viewer_api(pg_url: str, tmp_path_factory: pytest.TempPathFactory):
    """``pirqa serve`` on the session's database and a local store of its own, for the
    viewer's tests: yields its environment and URL."""
    import os

    from fixtures_services import start_api

    root = tmp_path_factory.mktemp("viewer-api")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update(PIRQA_DATA_DIR=str(root / "var"), PIRQA_DATABASE_URL=pg_url,
               PIRQA_SECRET_KEY="viewer-test", PYTHONUNBUFFERED="1")
    proc, url = start_api(env, root / "api.log")
    try:
        yield env, url
    finally:
        proc.stop()


@pytest.mark.parametrize(("n_points", "form"), [(5_000_000, "ply"), (5_000_000, "copc")])
def test_the_viewer_opens_millions_of_points(browser, make_team, pg_url, millions, viewer_api,
                                             n_points: int, form: str) -> None:
    """A succeeded job whose completed.ply (or completed.copc.laz, streamed by octree level)
    holds ``n_points``: the page's load time and the frame times of the full cloud and of its
    level-of-detail copy (software WebGL)."""
    import os

    from pirqa import jobs
    from pirqa.config import Settings
    from pirqa.db import make_engine, make_sessionmaker
    from pirqa.storage import artifact_key, store_from_settings

    env, url = viewer_api
    team = make_team(roles=("member",))
    ply = millions(n_points, form)
    name, ctype = ("completed.ply", "application/x-ply") if form == "ply" else (
        "completed.copc.laz", "application/vnd.laszip+copc")
    settings = Settings.from_env(env)
    store = store_from_settings(settings)
    engine = make_engine(pg_url)
    with make_sessionmaker(engine)() as s:
        job = jobs.create_job(s, team_id=team.id, kind="complete", params={})
        jobs.start_attempt(s, job.id, task_id=None)
        key = artifact_key(team.id, job.id, name)
        store.put_file(key, ply)
        jobs.put_artifact(s, job_id=job.id, name=name, key=key, content_type=ctype,
                          size_bytes=ply.stat().st_size)
        jobs.succeed(s, job.id)
        job_id = job.id
    engine.dispose()
    page = None
    try:
        errors: list[str] = []
        page = new_page(browser, errors)
        page.goto(f"{url}/jobs/{job_id}")
        sign_in(page, team.keys["member"])
        t0 = time.monotonic()
        expect(page.locator("#viewer-status")).to_contain_text("points", timeout=300_000)
        load_s = time.monotonic() - t0
        status = page.inner_text("#viewer-status")
        assert f"{n_points:,}" in status, status
        assert 1 - near(canvas_pixels(page), BACKGROUND, tol=12) > 0.005
        full = page.evaluate("window.pirqaViewer.measure(5, 'full')")
        coarse = page.evaluate("window.pirqaViewer.measure(20, 'coarse')")
        lod = page.evaluate("window.pirqaViewer.movingPoints")
        first_view_s = page.get_attribute("#viewer-status", "data-first-view-s")
        assert (first_view_s is not None) == (form == "copc")
        # the page answers while the full cloud is shown (a click on the colour mode)
        t1 = time.monotonic()
        page.select_option("#colour-mode", "provenance")
        answer_s = time.monotonic() - t1
        shot(page, f"5-viewer-millions-{form}")
        if form == "copc":
            print(f"\nCOPC stream: first view after {float(first_view_s):.1f} s")
        print(f"\nviewer, {n_points:,} points ({form}), software WebGL (SwiftShader): page load to "
              f"first frame {load_s:.1f} s ({status}); full cloud frame median "
              f"{statistics.median(full):.0f} ms; level of detail ({lod:,} points) frame median "
              f"{statistics.median(coarse):.0f} ms; colour switch answered in {answer_s:.2f} s")
        assert 20_000 <= lod <= 500_000
        if form == "copc":  # a budget below the cloud: whole levels, an even subset
            page.goto(f"{url}/jobs/{job_id}?points=1000000")
            expect(page.locator("#viewer-status")).to_contain_text("points", timeout=300_000)
            status = page.inner_text("#viewer-status")
            shown = int(status.split(" points", 1)[0].replace(",", ""))
            assert 20_000 <= shown <= 1_000_000 and f"of {n_points:,} (octree levels 0-" in \
                status, status
            print(f"with ?points=1000000: {status}")
        assert not errors, errors
        bench = os.environ.get("PIRQA_WEB_BENCH_OUT")
        if bench:  # bench/web_bench.py renders these into BENCHMARKS.md
            Path(bench if form == "ply" else f"{bench}.copc").write_text(json.dumps({
                "points": n_points, "ply_mb": ply.stat().st_size / 1e6, "load_s": load_s,
                "first_view_s": float(first_view_s) if first_view_s else None,
                "full_ms": statistics.median(full), "full_frames": len(full),
                "lod_ms": statistics.median(coarse), "lod_frames": len(coarse),
                "lod_points": lod, "answer_s": answer_s}))
    finally:
        if page is not None:  # its millions of points leave the browser with it
            page.context.close()


def test_a_team_indexes_the_site_s_survey_from_its_page(browser, stack: Stack, live_api: str,
                                                        tmp_path: Path) -> None:
    """The site page's survey card: a committed LAS/LAZ upload indexed as the site's survey
    (an index job, its progress live); a failed index shown with its reason, the survey kept,
    and retried from the page."""
    from pirqa.client import PirqaClient
    from pirqa.io import write_cloud
    from pirqa.synth import make_survey

    key = member_key(stack, f"web-survey-{tmp_path.name[-8:]}")
    cloud, footprints = make_survey(4, n_points=20_000)
    good = tmp_path / "survey.laz"
    write_cloud(good, cloud)
    bad = tmp_path / "notes.laz"
    bad.write_text("field notes, not a cloud\n")
    with PirqaClient(live_api, key) as api:
        site = api.create_site("Mawchu Llacta", "EPSG:32718")
        for i, fp in enumerate(footprints):
            api.create_structure(site["id"], f"wall {i}", fp)
        notes = api.upload_file(bad)
        survey = api.upload_file(good)

    errors: list[str] = []
    page = new_page(browser, errors)
    page.goto(live_api + f"/sites/{site['id']}")
    sign_in(page, key)
    card = page.locator("#survey-card")
    expect(card.locator("#survey-current")).to_contain_text("No survey yet")
    # both LAS/LAZ uploads are offered, the newest first
    assert page.eval_on_selector_all("#survey-upload option", "os => os.map(o => o.value)") == \
        [survey["id"], notes["id"]]
    # every state the card shows, with its progress bar (the job may be quick)
    page.evaluate("""() => { window.seen = [];
      new MutationObserver(() => { const j = document.querySelector('#survey-job');
        if (j) window.seen.push([j.dataset.state, !!j.querySelector('progress')]); })
        .observe(document.querySelector('#survey-card'), { childList: true, subtree: true }); }""")
    page.click("#index-survey")
    job = page.locator("#survey-job")
    expect(card.locator("#survey-current")).to_contain_text(
        f"Survey: survey.laz, indexed: {len(cloud):,} points", timeout=120_000)
    expect(job).to_have_count(0)  # done: no job shown
    seen = page.evaluate("window.seen")
    assert seen and seen[0][0] in ("queued", "running") and all(bar for _, bar in seen), seen
    with PirqaClient(live_api, key) as api:
        row = api.site(site["id"])
        assert (row["survey_upload_id"], row["pending_survey_upload_id"]) == (survey["id"], None)
        [index] = api.jobs(kind="index")
        assert index["upload_id"] == survey["id"] and index["state"] == "succeeded"
    shot(page, "survey-indexed")

    # a file that is no LAS: its index fails, the page says why, the survey stays
    page.select_option("#survey-upload", notes["id"])
    page.click("#index-survey")
    expect(card.locator("#survey-error")).to_contain_text("does not start with 'LASF'",
                                                         timeout=120_000)
    expect(job).to_have_attribute("data-state", "failed")
    expect(card).to_contain_text("The site keeps its survey")
    expect(card.locator("#survey-current")).to_contain_text("Survey: survey.laz")
    failed_id = job.get_attribute("data-job")
    with PirqaClient(live_api, key) as api:
        first = api.job(failed_id)
        row = api.site(site["id"])
        assert (row["survey_upload_id"], row["pending_survey_upload_id"]) == \
            (survey["id"], notes["id"])
    shot(page, "survey-index-failed")
    # shown again on a fresh load of the page, and retried from it: the same job runs again
    page.reload()
    expect(card.locator("#survey-error")).to_contain_text("does not start with 'LASF'")
    page.click("#survey-retry")
    with PirqaClient(live_api, key) as api:
        wait_for(lambda: (api.job(failed_id)["finished_at"] or "") > first["finished_at"],
                 timeout=120, what="the retried index to end")
        again = api.job(failed_id)
        assert again["state"] == "failed" and "'LASF'" in again["error"]
        expect(job).to_have_attribute("data-state", "failed")
        expect(card.locator("#survey-error")).to_contain_text("does not start with 'LASF'")
        assert [j["id"] for j in api.jobs(kind="index")].count(failed_id) == 1
        assert api.site(site["id"])["survey_upload_id"] == survey["id"]
    assert errors == [], errors
