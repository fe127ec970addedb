"""MCOP projection and reprojection: kernel against reference, and the round-trip invariant."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from shapes import footprint_for, wall_along_curve

from pirqa.mcop import McopImage, load_mcop, parse_footprint, project_cloud, reproject, save_mcop
from pirqa.mcop.camera import replay
from pirqa.mcop.project import curve_coordinates, plan_camera

P = 0.02


def round_trip_scores(cloud, image: McopImage):
    out = reproject(image)
    to_input, _ = cKDTree(cloud.world()).query(out.world())
    to_output, _ = cKDTree(out.world()).query(cloud.world())
    return float(to_input.mean()), float((to_output < 2 * P).mean())


STRAIGHT = np.array([[0.0, 0.0], [5.0, 0.0]])
ARC = np.stack([4 * np.cos(np.linspace(0, 2.0, 40)), 4 * np.sin(np.linspace(0, 2.0, 40))], 1)
RING = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 3.5], [0.0, 3.5]])

CASES = {
    "straight": (STRAIGHT, False, {"thickness": 0.6, "height": 2.4}),
    "sloped_top": (STRAIGHT, False, {"thickness": 0.6, "height": lambda s: 1.5 + 0.2 * s}),
    "stepped_top": (STRAIGHT, False, {"thickness": 0.5, "height": lambda s: np.where(s < 2.5, 1.8,
                                                                                   2.6)}),
    "curved": (ARC, False, {"thickness": 0.5, "height": 2.0}),
    "closed_ring": (RING, True, {"thickness": 0.6, "height": 2.2}),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    centre, closed, kw = CASES[request.param]
    path = np.vstack([centre, centre[:1]]) if closed else centre
    cloud = wall_along_curve(path, **kw)
    fp = parse_footprint(footprint_for(centre, cloud.origin, closed=closed))
    return request.param, cloud, fp, project_cloud(cloud, fp)


def test_round_trip_precision_and_coverage(case):
    name, cloud, _, image = case
    precision, coverage = round_trip_scores(cloud, image)
    assert precision <= P, f"{name}: precision {precision:.4f} m"
    assert coverage >= 0.90, f"{name}: coverage {coverage:.3f}"


def test_rotation_columns_sum_to_pi(case):
    _, _, _, image = case
    assert np.abs(image.rotation.astype(np.float64).sum(axis=0) - np.pi).max() < 1e-5


def test_kernel_matches_reference(case):
    _, cloud, fp, _ = case
    cloud = cloud.subset(np.arange(0, len(cloud), 4))  # the reference is slow
    image = project_cloud(cloud, fp)
    ref = project_cloud(cloud, fp, reference=True)
    # the kernel walks from its lookup cell's segment while the distance drops; the
    # reference searches every segment: they may differ where the distance has a second
    # minimum further along (inside a corner's fan)
    assert (ref.mask != image.mask).mean() < 0.002
    both = ref.mask & image.mask
    close = np.abs(ref.depth[both] - image.depth[both]) < 0.002
    assert close.mean() > 0.998
    assert np.array_equal(ref.rotation, image.rotation)


def test_world_coordinates_keep_the_offset(case):
    _, cloud, _, image = case
    out = reproject(image)
    assert np.allclose(out.origin, cloud.origin)
    assert out.crs == cloud.crs
    lo, hi = cloud.world().min(0), cloud.world().max(0)
    world = out.world()
    assert np.all(world.min(0) > lo - 0.05) and np.all(world.max(0) < hi + 0.05)


def test_replayed_turtle_matches_the_closed_form():
    cloud = wall_along_curve(STRAIGHT, thickness=0.6, height=2.0)
    fp = parse_footprint(footprint_for(STRAIGHT, cloud.origin))
    image = project_cloud(cloud, fp)
    pos_u, pos_v, view_u, view_v = replay(image.rotation, image.start_u, image.pixel_size)
    col = 10
    j0 = int(np.argmax(image.rotation[:, col] > 0))
    k, rad = image.turn.arc_rows, image.turn.radius
    vc = P * (j0 + 0.5)
    c1 = image.start_u[col] - rad
    theta = np.arange(k + 1) * image.turn.step
    np.testing.assert_allclose(pos_u[j0:j0 + k + 1, col], c1 + rad * np.cos(theta), atol=1e-6)
    np.testing.assert_allclose(pos_v[j0:j0 + k + 1, col], vc + rad * np.sin(theta), atol=1e-6)
    # the view of each arc camera points at the arc centre
    np.testing.assert_allclose(view_u[j0:j0 + k + 1, col], -np.cos(theta), atol=1e-6)
    np.testing.assert_allclose(view_v[j0:j0 + k + 1, col], -np.sin(theta), atol=1e-6)
    # straight up before the turn, heading down after both turns
    assert np.allclose(pos_u[:j0 + 1, col], image.start_u[col])
    j2 = j0 + 2 * k + image.turn.top_rows
    assert np.all(np.diff(pos_v[j2:, col]) < 0)


def test_editing_the_guide_changes_the_reprojected_height():
    cloud = wall_along_curve(STRAIGHT, thickness=0.6, height=2.0)
    fp = parse_footprint(footprint_for(STRAIGHT, cloud.origin))
    image = project_cloud(cloud, fp, guide=2.0)
    top = np.quantile(reproject(image).world()[:, 2], 0.99)
    for new in (2.5, 1.6):
        moved = image.with_guide(new)
        assert np.abs(moved.rotation.sum(axis=0) - np.pi).max() < 1e-5
        top_new = np.quantile(reproject(moved).world()[:, 2], 0.99)
        assert top_new - top == pytest.approx(new - 2.0, abs=0.06)


def test_guide_from_footprint_property_and_list():
    cloud = wall_along_curve(STRAIGHT, thickness=0.6, height=2.0)
    fp = parse_footprint(footprint_for(STRAIGHT, cloud.origin, expected_height_m=2.6))
    image = project_cloud(cloud, fp)
    assert np.allclose(image.guide, 2.6)
    sloped = project_cloud(cloud, fp, guide=[1.8, 2.8])
    w = sloped.paths[0].width
    left = sloped.guide[:w]
    assert left[0] == pytest.approx(1.8) and left[-1] == pytest.approx(2.8)
    assert np.all(np.diff(left) >= 0)
    # path b walks the other way
    assert sloped.guide[w] == pytest.approx(2.8)


def test_mcop_file_round_trip(tmp_path):
    cloud = wall_along_curve(STRAIGHT, thickness=0.6, height=2.0)
    fp = parse_footprint(footprint_for(STRAIGHT, cloud.origin))
    image = project_cloud(cloud, fp)
    save_mcop(tmp_path / "a.npz", image)
    back = load_mcop(tmp_path / "a.npz")
    assert np.array_equal(back.channels, image.channels)
    assert np.array_equal(back.mask, image.mask)
    assert back.turn == image.turn and back.paths == image.paths
    assert back.footprint == fp.geojson and back.crs == "EPSG:32718"
    a, b = reproject(image).world(), reproject(back).world()
    assert np.array_equal(a, b)


def test_points_far_from_the_footprint_are_ignored():
    cloud = wall_along_curve(STRAIGHT, thickness=0.6, height=2.0)
    fp = parse_footprint(footprint_for(STRAIGHT, cloud.origin))
    image = project_cloud(cloud, fp)
    cam = plan_camera(cloud, fp)
    far = cloud.xyz.copy()
    far[:, 1] += 20.0
    s, _ = curve_coordinates(far, cam.lookup)
    assert np.all(s < 0)
    assert image.mask.sum() > 0.8 * len(cloud)


@pytest.mark.parametrize("kind", ["wall", "building", "tower"])
def test_synthetic_structures_round_trip(kind):
    from pirqa.synth import make_structure

    sample = make_structure(kind, seed=11)
    fp = parse_footprint(sample.footprint)
    for cloud in (sample.truth, sample.input):
        image = project_cloud(cloud, fp)
        assert np.abs(image.rotation.sum(axis=0) - np.pi).max() < 1e-5
        precision, coverage = round_trip_scores(cloud, image)
        assert precision <= P, f"{kind}: precision {precision:.4f} m"
        assert coverage >= 0.90, f"{kind}: coverage {coverage:.3f}"
