"""``pirqa project|complete`` on a real survey in feet (Autzen, NAD83 HARN Lambert in
international feet): metre settings are converted, a footprint that declares another CRS is
reprojected to the cloud's, as the workers do (one path: ``pirqa.mcop.units.cloud_frame``)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pyproj
import pytest

from pirqa.cli import main
from pirqa.complete import observed_share
from pirqa.io import read_cloud, write_cloud
from pirqa.mcop import load_mcop

AUTZEN = Path("/work/shared/data/real/autzen_trim.laz")
FOOT = 0.3048
LENGTH_FT = 100.0
START = (636400.0, 849200.0)  # in the park, where the survey has points


def _footprint(coords, crs: str | None = None) -> dict:
    fc = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
          "geometry": {"type": "LineString", "coordinates": [list(c) for c in coords]}}]}
    if crs:
        fc["crs"] = {"type": "name", "properties": {"name": crs}}
    return fc


def _wall_ft() -> list[tuple[float, float]]:
    return [START, (START[0] + LENGTH_FT, START[1])]


def _write(path: Path, obj: dict) -> str:
    path.write_text(json.dumps(obj))
    return str(path)


@pytest.fixture(scope="module")
def autzen_crs() -> pyproj.CRS:
    if not AUTZEN.exists():
        pytest.fail(f"{AUTZEN} is missing: the bundled real samples (/work/shared/data/real)")
    return pyproj.CRS.from_user_input(read_cloud(AUTZEN).crs)


def _project(tmp_path: Path, footprint: str, name: str) -> object:
    out = tmp_path / f"{name}.npz"
    assert main(["project", str(AUTZEN), "--footprint", footprint, "--out", str(out),
                 "--pixel-size", "0.05", "--height-px", "64"]) == 0
    return load_mcop(out)


def test_project_converts_metre_settings_for_a_cloud_in_feet(tmp_path: Path, autzen_crs,
                                                             capsys) -> None:
    assert [a.unit_name for a in autzen_crs.axis_info] == ["foot", "foot"]
    image = _project(tmp_path, _write(tmp_path / "wall.geojson", _footprint(_wall_ft())), "ft")
    # a 5 cm pixel is 0.164 ft, not 0.05 ft (1.5 cm); both faces of the 100 ft (30.5 m) wall
    # and its ends, imaged 1 m (not 1 ft) past each: 2 x 650 columns of 5 cm, not 2 x 2,000
    assert image.pixel_size == pytest.approx(0.05 / FOOT)
    assert image.width == 2 * _columns(LENGTH_FT * FOOT + 2 * 1.0, 0.05)
    assert image.meta["end_extension_m"] == pytest.approx(1.0 / FOOT)  # the image is in feet
    assert image.mask.any()
    assert "0.164 foot pixels" in capsys.readouterr().out


def test_a_footprint_in_another_crs_is_reprojected_to_the_clouds(tmp_path: Path,
                                                                 autzen_crs) -> None:
    native = _project(tmp_path, _write(tmp_path / "ft.geojson", _footprint(_wall_ft())), "ft")
    for crs in ("EPSG:4326", "EPSG:32610"):  # QGIS's lon/lat, and UTM 10N in metres
        to = pyproj.Transformer.from_crs(autzen_crs, crs, always_xy=True)
        coords = [to.transform(x, y) for x, y in _wall_ft()]
        moved = _project(tmp_path, _write(tmp_path / "other.geojson",
                                          _footprint(coords, crs)), crs.replace(":", "_"))
        assert (moved.width, moved.height, moved.pixel_size) == (native.width, native.height,
                                                                 native.pixel_size)
        assert (moved.mask == native.mask).mean() > 0.999
        back = np.array(moved.footprint["features"][0]["geometry"]["coordinates"])
        np.testing.assert_allclose(back, np.array(_wall_ft()), atol=1e-3)  # feet


def test_a_footprint_with_a_crs_and_a_cloud_without_one_is_refused(tmp_path: Path,
                                                                   capsys) -> None:
    cloud = read_cloud(AUTZEN)
    cloud = type(cloud)(xyz=cloud.xyz, origin=cloud.origin, colors=cloud.colors, crs=None)
    bare = tmp_path / "bare.ply"
    write_cloud(bare, cloud)
    fp = _write(tmp_path / "wgs.geojson", _footprint([(-123.07, 44.05), (-123.069, 44.05)],
                                                     "EPSG:4326"))
    code = main(["project", str(bare), "--footprint", fp, "--out", str(tmp_path / "x.npz")])
    assert code != 0 and not (tmp_path / "x.npz").exists()
    err = capsys.readouterr().err
    assert "EPSG:4326" in err and "no CRS" in err


def test_complete_gives_metres_correct_pixels_for_a_cloud_in_feet(tmp_path: Path,
                                                                  autzen_crs) -> None:
    fp = _write(tmp_path / "wall.geojson", _footprint(_wall_ft()))
    out = tmp_path / "done"
    assert main(["complete", str(AUTZEN), "--footprint", fp, "--out-dir", str(out),
                 "--method", "telea", "--no-mesh", "--pixel-size", "0.05", "--height-px", "64",
                 "--min-observed", "0"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["image_size"]["pixel_size"] == pytest.approx(0.05 / FOOT)
    image = load_mcop(out / "output.mcop.npz")
    assert image.width == 2 * _columns(LENGTH_FT * FOOT + 2 * 1.0, 0.05)
    completed = read_cloud(out / "completed.laz")
    assert pyproj.CRS.from_user_input(completed.crs).equals(autzen_crs)  # still in feet
    # the report names the image's unit and gives the guide in metres: this stretch of the
    # park is flat, so the guide is the estimate's floor of 0.3 m (0.98 ft, not 0.3 ft)
    assert report["length_unit"] == report["image_size"]["length_unit"] == "foot"
    assert report["guide_max_m"] == pytest.approx(image.guide.max() * FOOT)
    assert report["guide_max_m"] == report["image_size"]["guide_max_m"] == pytest.approx(0.3)
    # the evidence gate counts cells of 10 cm (0.328 ft), not of 0.1 ft
    image_in = load_mcop(out / "input.mcop.npz")
    share = observed_share(image_in, cell_m=0.1 / FOOT)
    assert report["observed_share"] == pytest.approx(share, abs=1e-4)
    assert abs(observed_share(image_in, cell_m=0.1) - share) > 0.005  # the two differ here


def _columns(length_m: float, pixel_m: float) -> int:
    """The columns of one camera path along an open footprint this long (with its ends)."""
    return math.ceil(round(length_m / pixel_m, 6))


def test_corners_are_rounded_by_half_a_metre_in_feet(tmp_path: Path, autzen_crs) -> None:
    """A square building 40 ft on a side: its corners are rounded by arcs of 0.5 m (1.64 ft),
    so a path is 4 x 40 ft - 8 r + 2 pi r long; arcs of 0.5 ft would make 12 columns more."""
    side = 40.0
    ring = [START, (START[0] + side, START[1]), (START[0] + side, START[1] + side),
            (START[0], START[1] + side), START]
    fc = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
          "geometry": {"type": "Polygon", "coordinates": [[list(c) for c in ring]]}}]}
    image = _project(tmp_path, _write(tmp_path / "square.geojson", fc), "square")
    r = 0.5 / FOOT
    expected = (4 * side - 8 * r + 2 * math.pi * r) * FOOT / 0.05
    assert abs(image.width / 2 - expected) <= 1, (image.width / 2, expected)


def test_a_refused_size_is_told_in_metres_and_its_fix_holds(tmp_path: Path, autzen_crs,
                                                            capsys) -> None:
    """A 5 m guide does not fit in 64 rows of 5 cm: the message gives metres (5.00 m, rows of
    0.05 m), not the feet the image is in (16.40 ft, 0.164), and the pixel size it names, in
    metres, holds the guide."""
    fp = _write(tmp_path / "wall.geojson", _footprint(_wall_ft()))
    out = tmp_path / "tall.npz"
    args = ["project", str(AUTZEN), "--footprint", fp, "--out", str(out), "--height-px", "64",
            "--guide-height", "5"]
    assert main([*args, "--pixel-size", "0.05"]) == 2
    err = capsys.readouterr().err.strip()
    assert "the guide reaches 5.00 m but 64 rows of 0.05 m hold 2.30 m up the face" in err
    fix = re.search(r"--pixel-size ([0-9.]+)", err)
    assert fix is not None and not out.exists(), err
    assert 0.05 < float(fix.group(1)) < 0.2  # metres: in feet it would read 0.3 or more
    assert main([*args, "--pixel-size", fix.group(1)]) == 0
    assert load_mcop(out).pixel_size == pytest.approx(float(fix.group(1)) / FOOT)
