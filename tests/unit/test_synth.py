"""Synthetic eroded structures: determinism, sampling density, unbalanced erosion, footprints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from pirqa import cli
from pirqa.errors import PirqaInputError
from pirqa.io import read_cloud
from pirqa.synth import (
    END,
    INNER,
    KINDS,
    NICHE,
    OUTER,
    REVEAL,
    SPACING,
    TOP,
    make_structure,
)

SMALL = 40_000  # points in the truth: enough for statistics, fast on a CPU


@pytest.fixture(scope="module")
def samples():
    """One small sample of each kind, shared by the read-only tests."""
    return {kind: make_structure(kind, 7, n_points=SMALL) for kind in KINDS}


def feature(sample):
    return sample.footprint["features"][0]


def height_above_ground(sample, cloud=None):
    cloud = sample.truth if cloud is None else cloud
    return cloud.world()[:, 2] - feature(sample)["properties"]["ground_z"]


def kept_mask(sample) -> np.ndarray:
    kept = np.zeros(len(sample.truth), dtype=bool)
    kept[sample.input.extra["truth_index"]] = True
    return kept


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_gives_the_same_sample(kind):
    a = make_structure(kind, 11, n_points=15_000, shadows=True)
    b = make_structure(kind, 11, n_points=15_000, shadows=True)
    for x, y in ((a.truth, b.truth), (a.input, b.input)):
        np.testing.assert_array_equal(x.xyz, y.xyz)
        np.testing.assert_array_equal(x.origin, y.origin)
        np.testing.assert_array_equal(x.colors, y.colors)
        assert x.extra.keys() == y.extra.keys()
        for name in x.extra:
            np.testing.assert_array_equal(x.extra[name], y.extra[name])
    assert a.footprint == b.footprint
    c = make_structure(kind, 12, n_points=15_000)
    assert len(c.truth) != len(a.truth) or not np.array_equal(c.truth.xyz, a.truth.xyz)
    assert c.footprint != a.footprint


# ----------------------------------------------------------------------------- sizes, density


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n", [20_000, 120_000])
def test_n_points_sets_the_truth_size(kind, n):
    sample = make_structure(kind, 3, n_points=n)
    assert abs(len(sample.truth) - n) < 0.08 * n
    assert 0 < len(sample.input) < len(sample.truth)


def test_natural_density_is_one_point_per_four_square_centimetres():
    sample = make_structure("wall", 4, height_m=2.0, thickness_m=0.5)
    props = feature(sample)["properties"]
    assert props["sample_spacing_m"] == SPACING
    line = shapely.LineString(feature(sample)["geometry"]["coordinates"])
    surface = sample.truth.extra["surface"]
    # each face of a free-standing wall is centre-line length x height (the bend's mitre
    # lengthens one face and shortens the other by the same amount)
    faces = np.count_nonzero((surface == OUTER) | (surface == INNER))
    density = faces / (2 * line.length * 2.0)
    assert density == pytest.approx(1 / SPACING**2, rel=0.03)  # 2,500 points per m^2
    # and the top: centre-line length x thickness
    top = np.count_nonzero(surface == TOP)
    assert top / (line.length * 0.5) == pytest.approx(1 / SPACING**2, rel=0.05)


def test_points_are_jittered_not_on_a_lattice():
    sample = make_structure("wall", 5, n_points=10_000)
    z = height_above_ground(sample)
    frac = np.modf(z / feature(sample)["properties"]["sample_spacing_m"])[0]
    # stratified jitter fills each cell uniformly: the fractional offsets are spread out
    hist = np.histogram(frac, bins=10, range=(0, 1))[0]
    assert hist.min() > 0.5 * hist.mean()


# ----------------------------------------------------------------------------- erosion


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(6))
def test_erosion_is_vertically_unbalanced(kind, seed):
    sample = make_structure(kind, seed, n_points=30_000)
    z = height_above_ground(sample)
    kept = kept_mask(sample)
    top = z.max()
    bottom_third = kept[z < top / 3].mean()
    top_third = kept[z > 2 * top / 3].mean()
    assert bottom_third > 0.5  # the base mostly stands
    assert top_third < 0.5 * bottom_third  # the top is mostly gone
    assert kept[sample.truth.extra["surface"] == TOP].mean() < 0.4  # most of the top surface
    assert bottom_third < 0.995  # scattered holes reach the base too


def test_input_is_the_truth_minus_the_eroded_points(samples):
    for sample in samples.values():
        index = sample.input.extra["truth_index"]
        assert np.all(np.diff(index) > 0)
        np.testing.assert_array_equal(sample.input.origin, sample.truth.origin)
        np.testing.assert_array_equal(sample.input.xyz, sample.truth.xyz[index])
        np.testing.assert_array_equal(sample.input.colors, sample.truth.colors[index])
        np.testing.assert_array_equal(sample.input.extra["surface"],
                                      sample.truth.extra["surface"][index])


def test_collapsed_stretches_have_ragged_tops(samples):
    sample = samples["wall"]
    line = shapely.LineString(feature(sample)["geometry"]["coordinates"])
    world = sample.input.world()
    faces = np.isin(sample.input.extra["surface"], (OUTER, INNER))
    s = shapely.line_locate_point(line, shapely.points(world[faces, :2]))
    z = height_above_ground(sample, sample.input)[faces]
    bins = np.floor(s / 0.25).astype(int)
    tops = np.array([z[bins == b].max() for b in np.unique(bins)])
    expected = feature(sample)["properties"]["expected_height_m"]
    assert tops.min() < 0.5 * expected  # somewhere the wall has collapsed
    assert np.abs(np.diff(tops)).max() > 0.15  # and its remaining top is ragged


# ----------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("kind", KINDS)
def test_footprint_is_valid_geojson_on_the_centre_line(samples, kind):
    sample = samples[kind]
    fc = json.loads(json.dumps(sample.footprint))  # plain JSON types only
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 1
    feat = fc["features"][0]
    assert feat["type"] == "Feature"
    props = feat["properties"]
    assert isinstance(props["expected_height_m"], float)
    assert isinstance(props["ground_z"], float)
    geometry = shapely.geometry.shape(feat["geometry"])
    assert geometry.is_valid
    if kind == "wall":
        assert feat["geometry"]["type"] == "LineString"
        line = geometry
    else:
        assert feat["geometry"]["type"] == "Polygon"
        ring = feat["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1]
        assert shapely.LinearRing(ring).is_ccw  # RFC 7946: exterior rings counter-clockwise
        line = geometry.exterior
        if kind == "tower":
            assert len(ring) > 48
        else:
            assert len(ring) == 5
    x, y = np.asarray(line.coords).mean(axis=0)
    assert 700_000 <= x <= 720_000 and 8_500_000 <= y <= 8_520_000
    # both faces lie half a thickness from the footprint: it is the wall's centre line
    world = sample.truth.world()
    surface = sample.truth.extra["surface"]
    half = props["thickness_m"] / 2
    for code in (OUTER, INNER):
        pts = world[surface == code][::7, :2]
        d = shapely.distance(line, shapely.points(pts))
        assert np.median(d) == pytest.approx(half, abs=0.02)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", range(8))
def test_heights_and_thickness_in_range(kind, seed):
    sample = make_structure(kind, seed, n_points=5_000)
    props = feature(sample)["properties"]
    assert 1.5 <= props["expected_height_m"] <= 6.0
    assert 0.4 <= props["thickness_m"] <= 1.0
    z = height_above_ground(sample)
    assert z.min() > -0.06 and z.max() < 6.06  # stones protrude a few centimetres at most
    assert props["max_height_m"] <= 6.0


def test_requested_height_and_thickness_are_honoured():
    sample = make_structure("wall", 1, height_m=2.25, thickness_m=0.55, n_points=20_000)
    props = feature(sample)["properties"]
    assert props["expected_height_m"] == 2.25 and props["thickness_m"] == 0.55
    assert height_above_ground(sample).max() == pytest.approx(2.25, abs=0.06)


def test_building_has_gables_doorways_and_niches(samples):
    sample = samples["building"]
    props = feature(sample)["properties"]
    surface = sample.truth.extra["surface"]
    z = height_above_ground(sample)
    assert props["max_height_m"] > props["expected_height_m"] + 0.5  # gable end walls
    assert z.max() > props["expected_height_m"] + 0.5
    assert props["doorways"] >= 1 and np.count_nonzero(surface == REVEAL) > 0
    assert props["niches"] >= 1 and np.count_nonzero(surface == NICHE) > 0
    # the doorway goes through the wall: near the ground, the outer face has a gap as wide
    ring = shapely.LinearRing(feature(sample)["geometry"]["coordinates"][0])
    outer = (surface == OUTER) & (z < 1.0)
    s = np.sort(shapely.line_locate_point(ring, shapely.points(sample.truth.world()[outer,
                                                                                      :2])))
    assert np.diff(s).max() > 0.6


def test_free_standing_wall_has_end_faces(samples):
    assert np.count_nonzero(samples["wall"].truth.extra["surface"] == END) > 0


def test_tower_is_round(samples):
    sample = samples["tower"]
    ring = np.asarray(feature(sample)["geometry"]["coordinates"][0][:-1])
    centre = ring.mean(axis=0)
    radius = np.hypot(*(ring - centre).T)
    assert radius.std() < 1e-6 * radius.mean()
    world = sample.truth.world()
    outer = world[sample.truth.extra["surface"] == OUTER]
    r = np.hypot(*(outer[:, :2] - centre).T)
    assert np.median(r) == pytest.approx(radius.mean() + feature(sample)["properties"][
        "thickness_m"] / 2, abs=0.02)


def test_georeferenced_float32_around_a_local_origin(samples):
    for sample in samples.values():
        truth = sample.truth
        assert truth.crs == "EPSG:32718"
        assert truth.xyz.dtype == np.float32
        assert 700_000 <= truth.origin[0] <= 720_000
        assert 8_500_000 <= truth.origin[1] <= 8_520_000
        assert 3_000 <= truth.origin[2] <= 4_500
        assert np.abs(truth.xyz).max() < 100  # local coordinates stay small


# ----------------------------------------------------------------------------- colour


def test_stones_in_varied_earth_colours_with_darker_mortar(samples):
    colors = samples["building"].truth.colors
    assert colors.min() >= 0 and colors.max() <= 1
    luminance = colors.mean(axis=1)
    dark, light = np.quantile(luminance, [0.1, 0.9])
    assert light - dark > 0.15  # stones and joints differ clearly
    warm = colors[:, 0] - colors[:, 2]
    assert np.median(warm) > 0.03  # earth tones: more red than blue
    assert np.quantile(warm, 0.1) < 0.03 < np.quantile(warm, 0.9)  # greys as well as ochres


def test_surface_roughness_along_the_normal(samples):
    sample = samples["wall"]
    line = shapely.LineString(feature(sample)["geometry"]["coordinates"])
    outer = sample.truth.world()[sample.truth.extra["surface"] == OUTER][:, :2]
    d = shapely.distance(line, shapely.points(outer)) - feature(sample)["properties"][
        "thickness_m"] / 2
    spread = np.quantile(d, 0.95) - np.quantile(d, 0.05)
    assert 0.015 < spread < 0.1  # stones protrude and recess by centimetres


def test_shadows_darken_flagged_input_points_only():
    sample = make_structure("building", 2, n_points=30_000, shadows=True)
    shadow = sample.input.extra["shadow"]
    assert shadow.dtype == np.bool_
    assert 0.02 < shadow.mean() < 0.5
    truth_colors = sample.truth.colors[sample.input.extra["truth_index"]]
    np.testing.assert_array_equal(sample.input.colors[~shadow], truth_colors[~shadow])
    ratio = sample.input.colors[shadow].sum() / truth_colors[shadow].sum()
    assert 0.3 < ratio < 0.55
    assert "shadow" not in make_structure("building", 2, n_points=30_000).input.extra


# ----------------------------------------------------------------------------- errors and CLI


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"kind": "pyramid"}, "unknown structure kind 'pyramid'"),
    ({"seed": -1}, "seed must be a non-negative integer"),
    ({"n_points": 10}, "n_points must be between"),
    ({"height_m": 40.0}, "height_m must be between"),
    ({"thickness_m": 0.0}, "thickness_m must be between"),
])
def test_bad_arguments_raise_input_errors(kwargs, match):
    args = {"kind": "wall", "seed": 0, **kwargs}
    with pytest.raises(PirqaInputError, match=match):
        make_structure(args.pop("kind"), args.pop("seed"), **args)


def test_cli_writes_input_truth_and_footprint(tmp_path, capsys):
    out = tmp_path / "sample"
    code = cli.main(["synth", "--kind", "tower", "--seed", "5", "--points", "20000",
                     "--shadows", "--out-dir", str(out)])
    assert code == 0
    printed = capsys.readouterr().out.strip()
    assert len(printed.splitlines()) == 1 and "tower seed 5" in printed
    expected = make_structure("tower", 5, n_points=20_000, shadows=True)
    got_input = read_cloud(out / "input.ply")
    got_truth = read_cloud(out / "truth.ply")
    assert len(got_input) == len(expected.input) and len(got_truth) == len(expected.truth)
    assert np.abs(got_input.world() - expected.input.world()).max() < 1e-3
    np.testing.assert_array_equal(got_input.extra["truth_index"], expected.input.extra[
        "truth_index"])
    np.testing.assert_array_equal(got_input.extra["shadow"], expected.input.extra["shadow"])
    assert got_input.crs == "EPSG:32718"
    footprint = json.loads((out / "footprint.geojson").read_text())
    assert footprint == json.loads(json.dumps(expected.footprint))


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = cli.main(["synth", "--kind", "wall", "--seed", "1", "--out-dir", str(blocker)])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a folder" in err
    assert cli.main(["synth", "--kind", "wall", "--seed", "1", "--points", "5",
                     "--out-dir", str(tmp_path / "x")]) == 2
    assert "n_points must be between" in capsys.readouterr().err


def test_a_survey_holds_each_structure_at_its_grid_node_with_its_footprint() -> None:
    from pirqa.mcop.footprint import footprint_bounds, parse_footprint
    from pirqa.synth import make_survey

    cloud, footprints = make_survey(4, spacing=40.0, n_points=20_000)
    world = cloud.world()
    assert cloud.crs == "EPSG:32718" and len(footprints) == 4
    np.testing.assert_allclose(world.min(axis=0), [500_000.0, 8_600_000.0, 3_200.0])
    for i, fp in enumerate(footprints):
        x0, y0, x1, y1 = footprint_bounds(parse_footprint(fp), 1.5)
        assert x0 >= 500_000.0 + 40.0 * (i % 2) - 1.5 and x1 < 500_000.0 + 40.0 * (i % 2 + 1)
        assert y0 >= 8_600_000.0 + 40.0 * (i // 2) - 1.5
        inside = ((world[:, 0] >= x0) & (world[:, 0] <= x1) & (world[:, 1] >= y0)
                  & (world[:, 1] <= y1))
        # each box holds its own structure only: a quarter of the survey, give or take
        assert 0.1 < inside.mean() < 0.5
        assert fp["features"][0]["properties"]["expected_height_m"] == 1.5
