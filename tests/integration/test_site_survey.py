"""One survey cloud, many structures, over HTTP on the real stack (``pirqa serve``, Celery
workers, PostgreSQL, Redis, SeaweedFS): an upload is indexed once into COPC by an ``index``
job, every structure job of its site reads only its bounds from that index by range requests,
``POST /v1/sites/{id}/jobs`` submits one job per structure, and bad input is refused at the
door or fails the job with the CLI's words, leaving nothing half-written."""

from __future__ import annotations

import json
import struct
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from fixtures_services import Stack, member_key, wait_for
from sqlalchemy.orm import Session

from pirqa.client import ApiError, PirqaClient

pytestmark = [pytest.mark.integration]

N_WALLS = 9  # on a 3 x 3 grid, 30 m apart
SPACING = 30.0
FAST = {"node_points": 1_000}  # small nodes: a structure's bounds meet few of them


@pytest.fixture(scope="module")
def survey(tmp_path_factory) -> dict:
    """Nine synthetic eroded walls on a grid as one LAZ survey, their footprints, and the
    first wall alone in a LAZ file of the survey's own points (same scale and offset)."""
    import laspy

    from pirqa.io import write_cloud
    from pirqa.mcop.footprint import footprint_bounds, parse_footprint
    from pirqa.synth import make_survey

    work = tmp_path_factory.mktemp("site-survey")
    cloud, footprints = make_survey(N_WALLS, spacing=SPACING, n_points=40_000)
    path = work / "survey.laz"
    write_cloud(path, cloud)
    # the first wall alone: the survey's points (same integer grid) inside a box well beyond
    # what a job reads (its footprint's bounds grown by the 1.5 m crop buffer)
    x0, y0, x1, y1 = footprint_bounds(parse_footprint(footprints[0]), 4.0)
    las = laspy.read(path)
    inside = (las.x >= x0) & (las.x <= x1) & (las.y >= y0) & (las.y <= y1)
    las.points = las.points[np.asarray(inside)]
    alone = work / "wall0.laz"
    las.write(alone)
    return {"path": path, "alone": alone, "footprints": footprints, "points": len(cloud),
            "work": work}


@pytest.fixture(scope="module")
def site(stack: Stack, live_api: str, survey: dict) -> dict:
    """A team's site with the nine structures and the survey uploaded (not indexed yet)."""
    key = member_key(stack, "survey-team")
    with PirqaClient(live_api, key) as api:
        row = api.create_site("Mawchu Llacta", "EPSG:32718")
        structures = [api.create_structure(row["id"], f"wall {i}", fp)
                      for i, fp in enumerate(survey["footprints"])]
        upload = api.upload_file(survey["path"])
    return {"key": key, "site": row, "structures": structures, "upload": upload}


def job_count(api: PirqaClient) -> int:
    return api._json(api.http.get("/v1/jobs", params={"limit": 1}), 200)["total"]


def mcop_of(api: PirqaClient, job: dict, target: Path) -> dict[str, np.ndarray]:
    art = next(a for a in api.artifacts(job["id"]) if a["name"] == "mcop.npz")
    api.download(art, target)
    with np.load(target) as data:
        return {k: data[k] for k in data.files}


def indexed(api: PirqaClient, site: dict) -> dict:
    job = api.index_survey(site["site"]["id"], site["upload"]["id"], FAST)
    done = api.wait_job(job["id"], timeout=120, poll=0.2)
    assert done["state"] == "succeeded", done["error"]
    return done


def test_an_upload_is_indexed_once_and_becomes_the_site_s_survey(
        stack: Stack, live_api: str, site: dict, survey: dict) -> None:
    with PirqaClient(live_api, site["key"]) as api:
        first = api.http.post("/v1/jobs", json={"kind": "index", "site_id": site["site"]["id"],
                                                "upload_id": site["upload"]["id"],
                                                "params": FAST})
        assert first.status_code in (200, 202), first.text  # 200: another test indexed first
        job = first.json()
        assert job["kind"] == "index" and job["upload_id"] == site["upload"]["id"]
        row = api.site(site["site"]["id"])  # its survey once indexed, not before
        assert (row["survey_upload_id"], row["pending_survey_upload_id"]) in (
            (None, site["upload"]["id"]), (site["upload"]["id"], None)), row
        done = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert done["state"] == "succeeded", done["error"]
        row = api.site(site["site"]["id"])
        assert row["survey_upload_id"] == site["upload"]["id"]
        assert row["pending_survey_upload_id"] is None
        assert done["stage"] == "done" and done["progress"] == 1.0
        result = done["result"]
        assert result["copc"] == "artifact" and result["points"] == survey["points"]
        # its stages, as the projection worker reports them
        from pirqa.metrics import parse_exposition

        port = stack.metrics_ports["projection"]
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read()
        stages = {lab["stage"] for lab, _ in parse_exposition(text.decode())[
            "pirqa_job_stage_duration_seconds_count"] if lab["kind"] == "index"}
        assert stages == {"download", "index", "store"}
        arts = {a["name"]: a for a in api.artifacts(job["id"])}
        assert set(arts) == {"survey.copc.laz"} and arts["survey.copc.laz"]["size_bytes"] == \
            result["bytes"]
        # submitted again (by anyone of the team, any Idempotency-Key): the same job, no
        # second index
        again = api.http.post("/v1/jobs", headers={"Idempotency-Key": "another"}, json={
            "kind": "index", "upload_id": site["upload"]["id"], "params": FAST})
        assert again.status_code == 200 and again.json()["id"] == job["id"]
        index_jobs = api.jobs(kind="index")
        assert [j["id"] for j in index_jobs if j["upload_id"] == site["upload"]["id"]] == \
            [job["id"]]
        other = api.http.post("/v1/jobs", json={"kind": "index",
                                                "upload_id": site["upload"]["id"],
                                                "params": {"node_points": 5_000}})
        assert other.status_code == 409 and other.json()["error"]["code"] == "index_exists"
        assert job["id"] in other.json()["error"]["message"]


def test_a_structure_job_reads_its_bounds_from_the_index_and_matches_the_wall_alone(
        live_api: str, site: dict, survey: dict, tmp_path: Path) -> None:
    with PirqaClient(live_api, site["key"]) as api:
        index = indexed(api, site)
        wall0 = site["structures"][0]
        params = {"pixel_size": 0.04}
        [job] = api.submit_site_jobs(site["site"]["id"], "project", params,
                                     structure_ids=[wall0["id"]])
        assert job["structure_id"] == wall0["id"] and job["upload_id"] == site["upload"]["id"]
        from_index = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert from_index["state"] == "succeeded", from_index["error"]
        read = from_index["result"]["input"]
        assert read["read"] == "copc index" and read["object_bytes"] == index["result"]["bytes"]
        # one structure of nine: a small part of the index came over the wire
        share = read["bytes_read"] / read["object_bytes"]
        print(f"\none structure of {N_WALLS}: {read['bytes_read']:,} of "
              f"{read['object_bytes']:,} bytes ({share:.1%}) in {read['requests']} requests")
        assert share < 0.3, read
        # the same structure from a file that holds only it, downloaded whole
        alone = api.upload_file(survey["alone"])
        job = api.submit_job("project", wall0["id"], alone["id"], params)
        from_file = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert from_file["state"] == "succeeded", from_file["error"]
        assert from_file["result"]["input"]["read"] == "whole upload"
        a = mcop_of(api, from_index, tmp_path / "index.npz")
        b = mcop_of(api, from_file, tmp_path / "alone.npz")
        assert sorted(a) == sorted(b) and a["mask"].mean() > 0.05
        assert json.loads(str(a["meta"])) == json.loads(str(b["meta"]))
        # the same points; the two readers round the local float32 coordinates of a LAS
        # point a last bit apart (6e-8 m), hence a micrometre of tolerance
        for name in sorted(set(a) - {"meta", "channels"}):
            np.testing.assert_allclose(a[name], b[name], rtol=0, atol=1e-6, err_msg=name)
        # ... in another order (the index keeps them in octree order): the projection breaks
        # exact depth ties by order, so a few pixels take the colour of the other of two
        # points at one depth; depth and rotation are the same everywhere
        np.testing.assert_allclose(a["channels"][3:], b["channels"][3:], rtol=0, atol=1e-6)
        same = np.all(a["channels"][:3] == b["channels"][:3], axis=0)[a["mask"]]
        assert same.mean() > 0.995, same.mean()


def test_site_jobs_one_per_structure_share_the_index(live_api: str, site: dict) -> None:
    with PirqaClient(live_api, site["key"]) as api:
        indexed(api, site)
        jobs = api.submit_site_jobs(site["site"]["id"], "project", {"pixel_size": 0.05})
        assert [j["structure_id"] for j in jobs] == [s["id"] for s in site["structures"]]
        assert len({j["id"] for j in jobs}) == N_WALLS
        ends = [api.wait_job(j["id"], timeout=300, poll=0.3) for j in jobs]
        assert all(e["state"] == "succeeded" for e in ends), [e["error"] for e in ends]
        shares = [e["result"]["input"]["bytes_read"] / e["result"]["input"]["object_bytes"]
                  for e in ends]
        assert all(e["result"]["input"]["read"] == "copc index" for e in ends)
        assert max(shares) < 0.3, shares
        # a completion of two listed structures, in the order given
        two = [site["structures"][4]["id"], site["structures"][2]["id"]]
        jobs = api.submit_site_jobs(site["site"]["id"], "complete", {
            "method": "telea", "adapt_minutes": 0, "mesh": False, "tile": 256,
            "pixel_size": 0.04}, structure_ids=two)
        assert [j["structure_id"] for j in jobs] == two
        for j in jobs:
            done = api.wait_job(j["id"], timeout=300, poll=0.5)
            assert done["state"] == "succeeded", done["error"]
            assert done["result"]["input"]["read"] == "copc index"
            assert "completed.laz" in {a["name"] for a in api.artifacts(j["id"])}


def test_site_jobs_with_an_idempotency_key_are_submitted_once(live_api: str, site: dict) -> None:
    path = f"/v1/sites/{site['site']['id']}/jobs"
    two = [s["id"] for s in site["structures"][5:7]]
    body = {"kind": "project", "structure_ids": two, "params": {"pixel_size": 0.05}}
    with PirqaClient(live_api, site["key"]) as api:
        indexed(api, site)
        first = api.http.post(path, json=body, headers={"Idempotency-Key": "batch-1"})
        assert first.status_code == 202, first.text
        before = job_count(api)
        again = api.http.post(path, json=body, headers={"Idempotency-Key": "batch-1"})
        assert again.status_code == 200
        assert [j["id"] for j in again.json()["items"]] == \
            [j["id"] for j in first.json()["items"]]
        other = api.http.post(path, json={**body, "params": {"pixel_size": 0.04}},
                              headers={"Idempotency-Key": "batch-1"})
        assert other.status_code == 409 and "batch-1" in other.json()["error"]["message"]
        fewer = api.http.post(path, json={**body, "structure_ids": two[:1]},
                              headers={"Idempotency-Key": "batch-1"})
        assert fewer.status_code == 409
        assert job_count(api) == before
        for j in first.json()["items"]:
            assert api.wait_job(j["id"], timeout=120, poll=0.3)["state"] == "succeeded"
        # at once from four clients: one set of jobs, each client answered with it
        from concurrent.futures import ThreadPoolExecutor

        def post(_):
            with PirqaClient(live_api, site["key"]) as c:
                return c.http.post(path, json={**body, "structure_ids": two[::-1]},
                                   headers={"Idempotency-Key": "batch-2"})

        with ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(post, range(4)))
        assert sorted(r.status_code for r in answers) == [200, 200, 200, 202], \
            [r.text for r in answers]
        assert len({tuple(j["id"] for j in r.json()["items"]) for r in answers}) == 1
        assert job_count(api) == before + 2


def test_site_jobs_refuse_bad_structures_and_submit_nothing(stack: Stack, live_api: str,
                                                            site: dict) -> None:
    from fixtures_services import admin

    site_id = site["site"]["id"]
    ours = [s["id"] for s in site["structures"][:2]]
    with PirqaClient(live_api, site["key"]) as api:
        indexed(api, site)
        other_site = api.create_site("another site", "EPSG:32718")
        stray = api.create_structure(other_site["id"], "stray", _far_footprint(site, dx=0.0))
        far = api.create_structure(site_id, "far away", _far_footprint(site, dx=5_000.0))
        before = job_count(api)

        def refused(body: dict, status: int, code: str | None = None) -> str:
            r = api.http.post(f"/v1/sites/{site_id}/jobs", json=body)
            assert r.status_code == status, r.text
            if code is not None:
                assert r.json()["error"]["code"] == code, r.text
            return r.json()["error"]["message"]

        says = refused({"kind": "project", "structure_ids": [*ours, stray["id"]]}, 422,
                       "structure_of_another_site")
        assert stray["id"] in says and other_site["id"] in says and "Nothing was" in says
        says = refused({"kind": "project", "structure_ids": [*ours, far["id"]]}, 422,
                       "footprint_outside_cloud")
        assert "'far away'" in says and "outside the survey" in says and "same CRS" in says
        says = refused({"kind": "project", "structure_ids": [ours[0], ours[0]]}, 422)
        assert "more than once" in says
        refused({"kind": "project", "structure_ids": []}, 422)
        says = refused({"kind": "complete", "structure_ids": ours,
                        "params": {"adapt_minutes": -1}}, 422)
        assert "adapt_minutes" in says
        refused({"kind": "train"}, 422)
        # a structure of another team is one that does not exist for this one
        team2 = member_key(stack, "survey-other-team")
        with PirqaClient(live_api, team2) as api2:
            site2 = api2.create_site("theirs", "EPSG:32718")
            theirs = api2.create_structure(site2["id"], "theirs", _far_footprint(site, dx=0.0))
            r = api2.http.post(f"/v1/sites/{site_id}/jobs", json={"kind": "project"})
            assert r.status_code == 404  # nor may they submit to ours
        says = refused({"kind": "project", "structure_ids": [*ours, theirs["id"]]}, 404)
        assert theirs["id"] in says
        # a site without a survey says how to make one
        says = api.http.post(f"/v1/sites/{other_site['id']}/jobs",
                             json={"kind": "project"}).json()["error"]["message"]
        assert "no survey yet" in says and '"kind": "index"' in says
        assert job_count(api) == before  # nothing was submitted by any of these
    viewer = admin(stack, "create-key", "--team", "survey-team", "--role", "viewer")
    with PirqaClient(live_api, viewer) as api:
        r = api.http.post(f"/v1/sites/{site_id}/jobs", json={"kind": "project"})
        assert r.status_code == 403


def _far_footprint(site: dict, *, dx: float) -> dict:
    """The first structure's footprint moved ``dx`` metres east."""
    fp = json.loads(json.dumps(site["structures"][0]["footprint"]))
    geometry = fp["features"][0]["geometry"]
    geometry["coordinates"] = [[x + dx, y] for x, y in geometry["coordinates"]]
    return fp


def _store_keys(stack: Stack, prefix: str) -> list[str]:
    from pirqa.storage import store_from_settings

    return [o.key for o in store_from_settings(stack.settings()).list(prefix)]


def test_an_index_of_a_file_that_is_not_las_fails_and_leaves_nothing(
        stack: Stack, live_api: str, site: dict, tmp_path: Path) -> None:
    notes = tmp_path / "survey.xyz"
    notes.write_text("1 2 3\n4 5 6\n")
    with PirqaClient(live_api, site["key"]) as api:
        upload = api.upload_file(notes)
        job = api.index_survey(site["site"]["id"], upload["id"])
        done = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert done["state"] == "failed" and done["attempts"] == 1
        assert done["error"] == ("survey.xyz: a survey is indexed from a LAS or LAZ file, and "
                                 "this one is not (it does not start with 'LASF'); convert it "
                                 "to LAZ and upload it again.")
        assert api.artifacts(job["id"]) == []
        assert _store_keys(stack, f"teams/{job['team_id']}/jobs/{job['id']}/") == []
        # the failed index changed no survey: the site waits for it, its survey is the one
        # it had
        row = api.site(site["site"]["id"])
        assert row["survey_upload_id"] == site["upload"]["id"]
        assert row["pending_survey_upload_id"] == upload["id"]
        indexed(api, site)  # asked for again: the site waits for nothing
        assert api.site(site["site"]["id"])["pending_survey_upload_id"] is None


def test_a_failed_index_changes_no_survey_and_runs_again_when_submitted_again(
        stack: Stack, live_api: str, survey: dict, tmp_path: Path) -> None:
    """A site's survey is an upload whose index succeeded: a failed index leaves the site as
    it was (no survey: site jobs answer 409 with the job's reason; a survey: site jobs go on
    reading it), and submitting the index again runs the same job again."""
    from sqlalchemy import update

    from pirqa.db import Team, make_engine

    key = member_key(stack, "survey-retry")
    notes = tmp_path / "notes.xyz"
    notes.write_text("1 2 3\n4 5 6\n")

    def quota(points: int | None) -> None:
        engine = make_engine(stack.database_url)
        try:
            with Session(engine) as session:
                session.execute(update(Team).where(Team.id == team_id)
                                .values(quota_job_points=points))
                session.commit()
        finally:
            engine.dispose()

    with PirqaClient(live_api, key) as api:
        team_id = api._json(api.http.get("/v1/me"), 200)["team"]["id"]
        row = api.create_site("retried", "EPSG:32718")
        wall = api.create_structure(row["id"], "wall 0", survey["footprints"][0])
        site_jobs = f"/v1/sites/{row['id']}/jobs"

        def refused(*words: str) -> None:
            r = api.http.post(site_jobs, json={"kind": "project"})
            assert r.status_code == 409 and r.json()["error"]["code"] == "survey_not_indexed", \
                r.text
            says = r.json()["error"]["message"]
            for word in (*words, "submit its index again"):
                assert word in says, says

        bad = api.upload_file(notes)
        job = api.index_survey(row["id"], bad["id"])
        bad_end = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert bad_end["state"] == "failed"
        got = api.site(row["id"])
        assert (got["survey_upload_id"], got["pending_survey_upload_id"]) == (None, bad["id"])
        refused(job["id"], "does not start with 'LASF'")
        # a survey over the team's points quota fails too; once the quota is raised, the
        # same index submitted again runs again (202, one job) and makes the survey
        quota(100_000)
        good = api.upload_file(survey["path"])
        first = api.index_survey(row["id"], good["id"], FAST)
        done = api.wait_job(first["id"], timeout=120, poll=0.2)
        assert done["state"] == "failed" and "more than the 100,000" in done["error"]
        got = api.site(row["id"])
        assert (got["survey_upload_id"], got["pending_survey_upload_id"]) == (None, good["id"])
        refused(first["id"], "more than the 100,000")
        quota(None)
        again = api.http.post("/v1/jobs", json={"kind": "index", "site_id": row["id"],
                                                "upload_id": good["id"], "params": FAST})
        assert again.status_code == 202 and again.json()["id"] == first["id"], again.text
        done = api.wait_job(first["id"], timeout=120, poll=0.2)
        assert done["state"] == "succeeded" and done["attempts"] == 1, done  # reset by a retry
        got = api.site(row["id"])
        assert (got["survey_upload_id"], got["pending_survey_upload_id"]) == (good["id"], None)
        [ok] = api.submit_site_jobs(row["id"], "project", {"pixel_size": 0.05})
        assert ok["upload_id"] == good["id"] and ok["structure_id"] == wall["id"]
        # the bad file asked for as the survey again: it fails again, and loses nothing
        retried = api.index_survey(row["id"], bad["id"])
        assert retried["id"] == job["id"]
        done = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert done["state"] == "failed" and done["attempts"] == 1
        assert done["finished_at"] > bad_end["finished_at"] and "'LASF'" in done["error"]
        got = api.site(row["id"])
        assert (got["survey_upload_id"], got["pending_survey_upload_id"]) == (good["id"], bad["id"])
        [ok2] = api.submit_site_jobs(row["id"], "project", {"pixel_size": 0.04})
        assert ok2["upload_id"] == good["id"]
        for j in (ok, ok2):
            end = api.wait_job(j["id"], timeout=120, poll=0.2)
            assert end["state"] == "succeeded", end["error"]
            assert end["result"]["input"]["read"] == "copc index"
        assert api.artifacts(job["id"]) == []
        assert _store_keys(stack, f"teams/{team_id}/jobs/{job['id']}/") == []


def test_the_migration_leaves_a_survey_only_where_its_index_succeeded() -> None:
    """Sites made a survey of an upload at the index job's submission before 0007: one whose
    index has not succeeded (failed, or still running) is only waiting for it after the
    migration; one whose index succeeded keeps it."""
    from fixtures_services import migrating
    from sqlalchemy import text

    with migrating("pirqa_survey_pending", "0006") as (upgrade, engine):
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO teams (id, name, created_at) VALUES ('t', 't', "
                              "now())"))
            for name, state in [("ok", "succeeded"), ("bad", "failed"), ("busy", "running")]:
                conn.execute(text(
                    "INSERT INTO uploads (id, team_id, filename, size_bytes, sha256, part_size, "
                    "state, object_key, created_at) VALUES (:u, 't', 'survey.laz', 1, 'x', 1, "
                    "'committed', :u, now())"), {"u": f"u-{name}"})
                conn.execute(text(
                    "INSERT INTO jobs (id, team_id, kind, state, progress, attempts, "
                    "max_attempts, params, created_at, upload_id) VALUES (:j, 't', 'index', "
                    ":state, 0, 1, 3, '{}', now(), :u)"),
                    {"j": f"j-{name}", "state": state, "u": f"u-{name}"})
                conn.execute(text(
                    "INSERT INTO sites (id, team_id, name, crs, crs_wkt, created_at, "
                    "updated_at, survey_upload_id) VALUES (:s, 't', :s, 'EPSG:32718', '', "
                    "now(), now(), :u)"), {"s": f"s-{name}", "u": f"u-{name}"})
            conn.execute(text("INSERT INTO sites (id, team_id, name, crs, crs_wkt, created_at, "
                              "updated_at) VALUES ('s-none', 't', 'none', 'EPSG:32718', '', "
                              "now(), now())"))
        upgrade()
        with engine.connect() as conn:
            rows = {r[0]: (r[1], r[2]) for r in conn.execute(text(
                "SELECT id, survey_upload_id, pending_survey_upload_id FROM sites"))}
    assert rows == {"s-ok": ("u-ok", None), "s-bad": (None, "u-bad"),
                    "s-busy": (None, "u-busy"), "s-none": (None, None)}


def test_a_copc_upload_with_a_broken_hierarchy_fails_its_index_and_its_jobs(
        stack: Stack, live_api: str, site: dict, survey: dict, tmp_path: Path) -> None:
    from pirqa.io.copc import index_copc

    broken = tmp_path / "broken.copc.laz"
    index_copc(survey["path"], broken, node_points=1_000)
    raw = bytearray(broken.read_bytes())
    offset, size = struct.unpack_from("<QQ", raw, 375 + 54 + 5 * 8)  # the root hierarchy page
    raw[offset:offset + size] = bytes([0xFF]) * size
    broken.write_bytes(bytes(raw))
    with PirqaClient(live_api, site["key"]) as api:
        other = api.create_site("broken", "EPSG:32718")
        wall = api.create_structure(other["id"], "wall", survey["footprints"][0])
        upload = api.upload_file(broken)
        job = api.index_survey(other["id"], upload["id"])
        done = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert done["state"] == "failed" and done["attempts"] == 1
        assert done["error"].startswith("broken.copc.laz: ")
        assert "hierarchy is broken" in done["error"] and "\n" not in done["error"]
        assert api.artifacts(job["id"]) == []
        r = api.http.post(f"/v1/sites/{other['id']}/jobs", json={"kind": "project"})
        assert r.status_code == 409 and "hierarchy is broken" in r.json()["error"]["message"]
        # read as it is, the upload fails the structure's job with the same words
        [job] = api.submit_site_jobs(other["id"], "project", structure_ids=[wall["id"]],
                                     upload_id=upload["id"])
        done2 = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert done2["state"] == "failed" and "hierarchy is broken" in done2["error"]
        assert api.artifacts(job["id"]) == []


def test_bounds_outside_the_survey_fail_a_job_that_passed_the_door(
        stack: Stack, live_api: str, site: dict) -> None:
    """A job submitted before the survey's extent was known (written straight to the queue
    here) fails in the worker with the words of ``pirqa project`` and stores nothing."""
    import pirqa.queue as q
    from pirqa.db import Site, Structure, make_engine
    from pirqa.jobs import create_job, mark_enqueued

    with PirqaClient(live_api, site["key"]) as api:
        indexed(api, site)
    q.configure(stack.settings())
    engine = make_engine(stack.database_url)
    try:
        with Session(engine, expire_on_commit=False) as session:
            row = session.get(Site, site["site"]["id"])
            far = Structure(team_id=row.team_id, site_id=row.id, name="off the survey",
                            footprint=_far_footprint(site, dx=-9_000.0))
            session.add(far)
            session.commit()
            job = create_job(session, team_id=row.team_id, kind="project",
                             structure_id=far.id, upload_id=site["upload"]["id"])
            mark_enqueued(session, job.id, task_id=q.enqueue_job(job.id, "project"))
    finally:
        engine.dispose()
    with PirqaClient(live_api, site["key"]) as api:
        done = api.wait_job(job.id, timeout=120, poll=0.2)
        assert done["state"] == "failed", done
        assert done["error"].startswith("the COPC index of survey.laz: the requested bounds x ")
        assert "lie outside the survey" in done["error"] and "same CRS" in done["error"]
        assert api.artifacts(job.id) == []
        assert _store_keys(stack, f"teams/{job.team_id}/jobs/{job.id}/") == []


def test_a_survey_beyond_the_index_budget_is_refused_before_it_is_spilled(
        stack: Stack, live_api: str, survey: dict) -> None:
    from sqlalchemy import update

    from pirqa.db import Team, make_engine

    key = member_key(stack, "survey-small-quota")
    with PirqaClient(live_api, key) as api:
        row = api.create_site("too big", "EPSG:32718")
        team_id = api._json(api.http.get("/v1/me"), 200)["team"]["id"]
        engine = make_engine(stack.database_url)
        try:
            with Session(engine) as session:
                session.execute(update(Team).where(Team.id == team_id)
                                .values(quota_job_points=100_000))
                session.commit()
        finally:
            engine.dispose()
        upload = api.upload_file(survey["path"])
        job = api.index_survey(row["id"], upload["id"], FAST)
        done = api.wait_job(job["id"], timeout=120, poll=0.2)
        assert done["state"] == "failed" and done["stage"] == "download"
        assert done["error"] == (
            f"survey.laz: the survey holds {survey['points']:,} points, more than the 100,000 "
            "an index job may write; split it into parts, or ask an operator to raise the "
            "limit (PIRQA_MAX_INDEX_POINTS, or the team's quota_job_points).")
        assert _store_keys(stack, f"teams/{team_id}/jobs/{job['id']}/") == []


def test_deleting_the_survey_upload_deletes_its_index(stack: Stack, live_api: str,
                                                      survey: dict) -> None:
    key = member_key(stack, "survey-delete")
    with PirqaClient(live_api, key) as api:
        row = api.create_site("short-lived", "EPSG:32718")
        upload = api.upload_file(survey["path"])
        job = api.index_survey(row["id"], upload["id"], FAST)
        assert api.wait_job(job["id"], timeout=120, poll=0.2)["state"] == "succeeded"
        prefix = f"teams/{job['team_id']}/jobs/{job['id']}/"
        assert _store_keys(stack, prefix)
        assert api.http.delete(f"/v1/uploads/{upload['id']}").status_code == 204
        assert api.http.get(f"/v1/jobs/{job['id']}").status_code == 404
        assert api.site(row["id"])["survey_upload_id"] is None
        wait_for(lambda: not _store_keys(stack, prefix), timeout=10, what="the index to go")
        with pytest.raises(ApiError, match="not committed|does not exist"):
            api.index_survey(row["id"], upload["id"])



def test_a_footprint_collection_makes_a_site_s_structures_all_or_none(
        live_api: str, site: dict, survey: dict) -> None:
    features = []
    for i, fp in enumerate(survey["footprints"]):
        feature = json.loads(json.dumps(fp["features"][0]))
        feature["properties"]["name"] = f"house {i}"
        features.append(feature)
    collection = {"type": "FeatureCollection", "features": features}
    with PirqaClient(live_api, site["key"]) as api:
        row = api.create_site("from a collection", "EPSG:32718")
        path = f"/v1/sites/{row['id']}/structures/import"
        twice = {"type": "FeatureCollection",
                 "features": [*features, {**features[0], "properties": {"name": "house/3"}}]}
        r = api.http.post(path, json={"footprints": twice})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["message"] == (  # pirqa project --footprint's words
            "two structures are named 'house 3' and 'house/3', which share the folder "
            "'house_3'; give each its own name")
        unnamed = {"type": "FeatureCollection", "features": [
            *features[:2], {**features[2], "properties": {}}]}
        r = api.http.post(path, json={"footprints": unnamed})
        assert r.status_code == 422 and "feature 3 of 3 has no 'name'" in r.text
        wait_for(lambda: api.http.get(f"/v1/uploads/{site['upload']['id']}/preview")
                 .json()["state"] == "ready", timeout=60, what="the survey's preview")
        far = json.loads(json.dumps(features[1]))
        far["geometry"]["coordinates"] = [[x + 9_000, y] for x, y in
                                          far["geometry"]["coordinates"]]
        r = api.http.post(path, json={"footprints": {"type": "FeatureCollection",
                                                     "features": [features[0], far]},
                                      "upload_id": site["upload"]["id"]})
        assert r.status_code == 422 and r.json()["error"]["code"] == "footprint_outside_cloud"
        assert "structure 'house 1'" in r.json()["error"]["message"]
        assert api.structures(row["id"]) == []  # none of those made anything
        r = api.http.post(path, json={"footprints": collection,
                                      "upload_id": site["upload"]["id"]})
        assert r.status_code == 201, r.text
        made = r.json()["items"]
        assert [s["name"] for s in made] == [f"house {i}" for i in range(N_WALLS)]
        assert [s["id"] for s in api.structures(row["id"])] == [s["id"] for s in made]
        assert made[0]["expected_height_m"] == 1.5
