"""One survey cloud, many structures: ``pirqa index`` writes COPC, structures are read by
their bounds, a footprint file names many structures, and bad input fails cleanly."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import laspy
import numpy as np
import pytest

from pirqa.cli import main
from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError, FootprintError
from pirqa.io import copc, read_cloud, write_cloud
from pirqa.mcop import crop_to_footprint, load_mcop
from pirqa.mcop.footprint import footprint_bounds, load_footprints, safe_name
from pirqa.synth import make_structure

GAP = np.array([60.0, 25.0, 0.0])  # the wall stands this far from the house's corner


def _world_rows(cloud: PointCloud) -> np.ndarray:
    """The cloud's points as sorted rows (x, y, z, r, g, b): a multiset to compare."""
    rows = np.concatenate([cloud.world(), cloud.colors.astype(np.float64)], axis=1)
    return rows[np.lexsort(rows.T[::-1])]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> dict:
    """A survey of two structures on open ground (LAZ) and a footprint file naming both."""
    work = tmp_path_factory.mktemp("site")
    house = make_structure("building", 2, n_points=60_000)
    wall = make_structure("wall", 5, n_points=40_000)
    shift = house.input.world().min(axis=0) - wall.input.world().min(axis=0) + GAP
    moved = PointCloud.from_world(wall.input.world() + shift, colors=wall.input.colors)
    rng = np.random.default_rng(0)
    lo = house.input.world().min(axis=0)
    hi = np.maximum(house.input.world().max(axis=0), moved.world().max(axis=0))
    ground = rng.uniform([lo[0] - 5, lo[1] - 5, lo[2] - 0.1],
                         [hi[0] + 5, hi[1] + 5, lo[2]], (30_000, 3))
    world = np.concatenate([house.input.world(), moved.world(), ground])
    colors = np.concatenate([house.input.colors, moved.colors,
                             np.full((len(ground), 3), 0.4, dtype=np.float32)])
    survey = PointCloud.from_world(world, colors=colors, crs="EPSG:32718")
    write_cloud(work / "site.laz", survey)
    house_f = house.footprint["features"][0]
    wall_f = json.loads(json.dumps(wall.footprint["features"][0]))
    wall_f["geometry"]["coordinates"] = [[x + shift[0], y + shift[1]]
                                         for x, y in wall_f["geometry"]["coordinates"]]
    house_f["properties"]["name"] = "house 1"
    wall_f["properties"]["name"] = "wall A"
    if wall_f["properties"].get("ground_z") is not None:
        wall_f["properties"]["ground_z"] += shift[2]
    footprints = {"type": "FeatureCollection", "features": [house_f, wall_f]}
    (work / "site.geojson").write_text(json.dumps(footprints))
    return {"dir": work, "laz": work / "site.laz", "geojson": work / "site.geojson",
            "survey": read_cloud(work / "site.laz")}


@pytest.fixture(scope="module")
def indexed(site) -> Path:
    assert main(["index", str(site["laz"])]) == 0
    return site["dir"] / "site.copc.laz"


def test_index_writes_a_copc_file_with_every_point_reachable(site, indexed):
    assert copc.is_copc(indexed) and not copc.is_copc(site["laz"])
    with laspy.CopcReader.open(str(indexed)) as reader:
        assert reader.header.point_format.id == 7
        everything = reader.query()  # walks the hierarchy from the root
    assert len(everything) == len(site["survey"])
    whole = copc.read_copc(indexed)
    np.testing.assert_allclose(_world_rows(whole), _world_rows(site["survey"]), atol=1e-9)
    assert whole.crs and "32718" in whole.crs


def test_tiled_index_splits_the_survey_and_keeps_every_point(site, tmp_path, monkeypatch):
    monkeypatch.setattr(copc, "TILE_POINTS", 10_000)  # the path of a big survey: tiles on disk
    target = tmp_path / "tiled.copc.laz"
    report = copc.index_copc(site["laz"], target, node_points=2_000)
    assert report["tile_level"] >= 2 and report["tiles"] > 4 and report["levels"] > 3
    assert not list(tmp_path.glob(".pirqa-index-*"))  # the spill folder is gone
    with laspy.CopcReader.open(str(target)) as reader:
        assert len(reader.query()) == len(site["survey"])  # no node cut off from the root
        top = reader.query(level=0)
        assert 0 < len(top) <= 2_000  # the root is a thinning, not the survey
    np.testing.assert_allclose(_world_rows(copc.read_copc(target)),
                               _world_rows(site["survey"]), atol=1e-9)


def test_a_dense_tile_is_spilled_into_its_children_and_memory_stays_bounded(
        site, tmp_path, monkeypatch):
    """The house holds most of the survey: with small tiles its tiles are too big to split in
    memory, so each keeps its own node and is spilled again into its eight children; no
    array split in memory is bigger than two tiles, and every point is kept."""
    monkeypatch.setattr(copc, "TILE_POINTS", 3_000)
    sizes: list[int] = []
    split = copc._split

    def recording(records, *args, **kwargs):
        sizes.append(len(records))
        return split(records, *args, **kwargs)

    monkeypatch.setattr(copc, "_split", recording)
    target = tmp_path / "dense.copc.laz"
    report = copc.index_copc(site["laz"], target, node_points=500, chunk_points=7_000)
    assert report["spilled_tiles"] > 0 and len(sizes) > report["tiles"]
    assert max(sizes) <= 2 * 3_000, max(sizes)
    assert not list(tmp_path.glob(".pirqa-index-*"))
    with laspy.CopcReader.open(str(target)) as reader:
        assert len(reader.query()) == len(site["survey"])  # no node cut off from the root
        assert 0 < len(reader.query(level=0)) <= 500
        nodes = laspy.copc.load_octree_for_query(reader.source, reader.copc_info,
                                                 reader.root_page, query_bounds=None)
    assert len(nodes) == report["nodes"]
    assert all(0 < n.point_count <= 500 for n in nodes if n.key.level < copc.MAX_LEVEL)
    np.testing.assert_allclose(_world_rows(copc.read_copc(target)),
                               _world_rows(site["survey"]), atol=1e-9)


def test_a_structure_read_by_its_bounds_is_the_structure_cut_from_the_whole(site, indexed):
    for name, fp in load_footprints(site["geojson"]):
        box = footprint_bounds(fp, 1.5)
        part = read_cloud(indexed, bounds=box)
        assert len(part) < 0.8 * len(site["survey"]), name
        np.testing.assert_allclose(
            _world_rows(crop_to_footprint(part, fp, buffer_m=1.5)),
            _world_rows(crop_to_footprint(site["survey"], fp, buffer_m=1.5)), atol=1e-6)


def test_project_writes_one_mcop_file_per_named_structure(site, indexed, tmp_path):
    out = tmp_path / "mcop"
    assert main(["project", str(indexed), "--footprint", str(site["geojson"]),
                 "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["house_1.npz", "wall_A.npz"]
    # the same images as from the whole survey (read once, cropped per structure)
    whole = tmp_path / "whole"
    assert main(["project", str(site["laz"]), "--footprint", str(site["geojson"]),
                 "--out", str(whole)]) == 0
    for name in ("house_1.npz", "wall_A.npz"):
        a, b = load_mcop(out / name), load_mcop(whole / name)
        assert a.channels.shape == b.channels.shape
        assert abs(a.mask.mean() - b.mask.mean()) < 0.01 and a.mask.mean() > 0.02


def test_names_become_safe_folders_and_duplicates_are_refused(site, tmp_path):
    assert safe_name("house 1") == "house_1" and safe_name("../etc/x") == "etc_x"
    fc = json.loads(site["geojson"].read_text())
    fc["features"][1]["properties"]["name"] = "house_1"  # the same folder as "house 1"
    bad = tmp_path / "dup.geojson"
    bad.write_text(json.dumps(fc))
    with pytest.raises(FootprintError, match="share the folder 'house_1'"):
        load_footprints(bad)
    out = tmp_path / "out"
    assert main(["project", str(site["laz"]), "--footprint", str(bad), "--out", str(out)]) == 2
    assert not out.exists()
    del fc["features"][1]["properties"]["name"]
    bad.write_text(json.dumps(fc))
    with pytest.raises(FootprintError, match="feature 2 of 2 has no 'name'"):
        load_footprints(bad)


def test_bounds_outside_the_survey_fail_before_anything_is_written(site, indexed, tmp_path,
                                                                   capsys):
    fc = json.loads(site["geojson"].read_text())
    ring = fc["features"][0]["geometry"]["coordinates"][0]
    fc["features"][1] = {"type": "Feature", "properties": {"name": "far"},
                         "geometry": {"type": "Polygon", "coordinates": [
                             [[x + 5_000.0, y] for x, y in ring]]}}
    far = tmp_path / "far.geojson"
    far.write_text(json.dumps(fc))
    out = tmp_path / "out"
    assert main(["project", str(indexed), "--footprint", str(far), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "structure 'far'" in err and "outside the survey" in err
    assert not out.exists()  # the first structure was not written either
    with pytest.raises(CloudReadError, match="outside the survey"):
        copc.read_copc(indexed, (0.0, 0.0, 1.0, 1.0))


def test_a_broken_hierarchy_is_a_clear_error(indexed, tmp_path, capsys):
    raw = bytearray(indexed.read_bytes())
    # the copc info VLR's data follows the 375-byte header and a 54-byte VLR header:
    # center x/y/z, halfsize, spacing, then the root hierarchy page's offset and size
    at = 375 + 54 + 5 * 8
    offset, size = struct.unpack_from("<QQ", raw, at)
    raw[offset:offset + size] = bytes([0xFF]) * size  # every entry: garbage
    broken = tmp_path / "broken.copc.laz"
    broken.write_bytes(bytes(raw))
    with pytest.raises(CloudReadError, match="COPC") as exc:
        copc.read_copc(broken, (-1e9, -1e9, 1e9, 1e9))
    assert "pirqa index" in str(exc.value)
    fp = tmp_path / "fp.geojson"
    fp.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": {
        "type": "LineString", "coordinates": [[0, 0], [1e7, 1e7]]}}))
    out = tmp_path / "x.npz"
    assert main(["project", str(broken), "--footprint", str(fp), "--out", str(out)]) == 2
    assert "broken" in capsys.readouterr().err and not out.exists()
    # what the index job checks of a COPC upload, through a file object as from the store
    with open(broken, "rb") as f, pytest.raises(CloudReadError, match="hierarchy is broken"):
        copc.check_copc(f, name="broken.copc.laz")


def test_check_copc_reads_the_header_and_hierarchy_only(site, indexed):
    with open(indexed, "rb") as f:
        summary = copc.check_copc(f)
    world = site["survey"].world()
    assert summary["points"] == len(world)
    np.testing.assert_allclose(summary["bounds"], [*world.min(axis=0)[:2],
                                                   *world.max(axis=0)[:2]], atol=1e-3)


def test_a_collection_from_a_request_needs_a_name_for_each_structure(site):
    from pirqa.mcop.footprint import split_footprints

    obj = json.loads(site["geojson"].read_text())
    parts = split_footprints(obj, source="footprints")
    assert [(name, folder) for name, folder, _ in parts] == [("house 1", "house_1"),
                                                             ("wall A", "wall_A")]
    one = {"type": "FeatureCollection", "features": [
        {**obj["features"][1], "properties": {"expected_height_m": 2.0}}]}
    with pytest.raises(FootprintError, match="has no 'name' property"):
        split_footprints(one, source="footprints")
    [(name, folder, fp)] = split_footprints(one, default_name="from the file")
    assert (name, folder, fp.expected_height_m) == ("from the file", "from_the_file", 2.0)


def test_index_refuses_what_it_cannot_index(site, tmp_path, capsys):
    ply = tmp_path / "site.ply"
    ply.write_bytes(b"ply\n")
    assert main(["index", str(ply)]) == 2
    assert main(["index", str(site["laz"]), "--out", str(tmp_path / "site.laz")]) == 2
    assert "ends in .copc.laz" in capsys.readouterr().err
    garbage = tmp_path / "garbage.laz"
    garbage.write_bytes(b"LASF" + bytes(400))
    assert main(["index", str(garbage)]) == 2
    assert not (tmp_path / "garbage.copc.laz").exists()
    assert not list(tmp_path.glob("*.partial")) and not list(tmp_path.glob(".pirqa-index-*"))


def test_complete_restores_each_named_structure_into_its_own_folder(site, indexed, tmp_path):
    out = tmp_path / "restored"
    assert main(["complete", str(indexed), "--footprint", str(site["geojson"]),
                 "--out-dir", str(out), "--no-mesh", "--device", "cpu"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["house_1", "wall_A"]
    for name in ("house_1", "wall_A"):
        restored = read_cloud(out / name / "completed.ply")
        assert restored.extra["synthesised"].any() and not restored.extra["synthesised"].all()
        # every stage of the whole command is timed, this structure's read of its bounds first
        report = json.loads((out / name / "report.json").read_text())
        stages = list(report["timings_s"])
        assert stages[0] == "read" and stages[-1] == "write", stages
        assert {"crop", "project", "inpaint", "reproject"} <= set(stages)
        assert all(v >= 0 for v in report["timings_s"].values())
        assert report["peak_rss_mb"] > 50
