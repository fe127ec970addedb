"""Bad input to the MCOP commands: one clear line and exit code 2, never a traceback."""

import json

import numpy as np
import pytest
from shapes import footprint_for, wall_along_curve

from pirqa.cli import main
from pirqa.errors import FootprintError
from pirqa.io import write_cloud
from pirqa.mcop import parse_footprint

LINE = np.array([[0.0, 0.0], [4.0, 0.0]])


@pytest.fixture(scope="module")
def wall(tmp_path_factory):
    d = tmp_path_factory.mktemp("wall")
    cloud = wall_along_curve(LINE, thickness=0.5, height=1.8)
    write_cloud(d / "wall.ply", cloud)
    (d / "fp.geojson").write_text(json.dumps(footprint_for(LINE, cloud.origin)))
    return d, cloud


def run(capsys, *argv):
    code = main(list(map(str, argv)))
    captured = capsys.readouterr()
    return code, captured.err


def test_good_input_projects(wall, capsys, tmp_path):
    d, _ = wall
    code, _ = run(capsys, "project", d / "wall.ply", "--footprint", d / "fp.geojson",
                  "--out", tmp_path / "a.npz", "--previews", tmp_path / "prev")
    assert code == 0
    assert (tmp_path / "a.npz").stat().st_size > 1000
    assert sorted(p.name for p in (tmp_path / "prev").iterdir()) == [
        "color.png", "depth.png", "mask.png", "rotation.png"]
    code, _ = run(capsys, "reproject", tmp_path / "a.npz", "--out", tmp_path / "b.ply")
    assert code == 0 and (tmp_path / "b.ply").exists()
    code, _ = run(capsys, "preview", tmp_path / "a.npz", "--out-dir", tmp_path / "p2")
    assert code == 0 and len(list((tmp_path / "p2").glob("*.png"))) == 4


def _expect_error(capsys, argv, *words):
    code, err = run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for word in words:
        assert word.lower() in err.lower(), err
    return err


@pytest.mark.parametrize("name,content,words", [
    ("empty.ply", b"", ["empty"]),
    ("garbage.ply", b"\x00\x13garbage\xff" * 50, ["garbage.ply"]),
    ("garbage.laz", b"not a laz file at all" * 20, ["garbage.laz"]),
    ("truncated.ply", None, ["truncated"]),
    ("nan.xyz", b"0 0 0\nnan 1 1\n2 2 2\n", ["nan"]),
    ("cloud.obj", b"v 0 0 0\n", ["extension"]),
])
def test_bad_clouds(wall, capsys, tmp_path, name, content, words):
    d, _ = wall
    path = tmp_path / name
    if content is None:
        data = (d / "wall.ply").read_bytes()
        content = data[: len(data) // 2]
    path.write_bytes(content)
    _expect_error(capsys, ["project", path, "--footprint", d / "fp.geojson",
                           "--out", tmp_path / "o.npz"], *words)
    assert not (tmp_path / "o.npz").exists()


def _fc(geometry, **props):
    return {"type": "FeatureCollection",
            "features": [{"type": "Feature", "geometry": geometry, "properties": props}]}


@pytest.mark.parametrize("obj,words", [
    ("not json {", ["json"]),
    ({"type": "Point", "coordinates": [0, 0]}, ["FeatureCollection"]),
    ({"type": "FeatureCollection", "features": []}, ["exactly one"]),
    (_fc({"type": "Point", "coordinates": [0, 0]}), ["LineString", "Polygon"]),
    (_fc({"type": "LineString", "coordinates": [[0, 0], [0, 0]]}), ["two distinct"]),
    (_fc({"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [2, 2], [0, 0]]]}),
     ["degenerate"]),
    (_fc({"type": "Polygon", "coordinates": [[[0, 0], [2, 2], [2, 0], [0, 2], [0, 0]]]}),
     ["intersects itself"]),
    (_fc({"type": "LineString", "coordinates": [[0, 0], [2, 2], [2, 0], [0, 2]]}),
     ["crosses itself"]),
    (_fc({"type": "LineString", "coordinates": [[0, 0], [3, 0]]}, expected_height_m="tall"),
     ["expected_height_m"]),
])
def test_bad_footprints(wall, capsys, tmp_path, obj, words):
    d, _ = wall
    fp = tmp_path / "fp.geojson"
    fp.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    _expect_error(capsys, ["project", d / "wall.ply", "--footprint", fp,
                           "--out", tmp_path / "o.npz"], *words)


def test_footprint_outside_the_cloud(wall, capsys, tmp_path):
    d, cloud = wall
    far = footprint_for(LINE + 500.0, cloud.origin)
    fp = tmp_path / "far.geojson"
    fp.write_text(json.dumps(far))
    _expect_error(capsys, ["project", d / "wall.ply", "--footprint", fp,
                           "--out", tmp_path / "o.npz"], "outside the cloud", "CRS")


def test_missing_files(wall, capsys, tmp_path):
    d, _ = wall
    _expect_error(capsys, ["project", tmp_path / "nope.ply", "--footprint", d / "fp.geojson",
                           "--out", tmp_path / "o.npz"], "nope.ply")
    _expect_error(capsys, ["project", d / "wall.ply", "--footprint", tmp_path / "no.geojson",
                           "--out", tmp_path / "o.npz"], "not found")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 broken")
    _expect_error(capsys, ["reproject", tmp_path / "bad.npz", "--out", tmp_path / "x.ply"],
                  "bad.npz")


def test_bad_numbers(wall, capsys, tmp_path):
    d, _ = wall
    _expect_error(capsys, ["project", d / "wall.ply", "--footprint", d / "fp.geojson",
                           "--out", tmp_path / "o.npz", "--pixel-size", "0"], "pixel size")


def test_parse_footprint_accepts_a_bare_feature():
    fp = parse_footprint({"type": "Feature", "properties": {"ground_z": 12.5},
                          "geometry": {"type": "LineString", "coordinates": [[0, 0], [3, 1]]}})
    assert fp.ground_z == 12.5 and not fp.closed
    with pytest.raises(FootprintError, match="holes"):
        parse_footprint(_fc({"type": "Polygon", "coordinates": [
            [[0, 0], [5, 0], [5, 5], [0, 5], [0, 0]], [[1, 1], [2, 1], [2, 2], [1, 1]]]}))
