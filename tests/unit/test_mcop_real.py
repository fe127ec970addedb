"""Real scans: an IGN LiDAR HD house cropped by a hand-drawn footprint projects and reprojects."""

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pirqa.io import read_cloud
from pirqa.mcop import crop_to_footprint, load_footprint, project_cloud, reproject
from pirqa.mcop.deshadow import deshadow

DATA = Path(__file__).parents[1] / "data" / "real"


def test_ign_house_projects_and_reprojects():
    cloud = read_cloud(DATA / "ign_lidarhd_houses_subset.laz")
    fp = load_footprint(DATA / "ign_house1_footprint.geojson")
    house = crop_to_footprint(cloud, fp, buffer_m=1.5)
    assert 500 < len(house) < len(cloud)
    world = house.world()
    assert world[:, 0].min() > 870281.5 - 1.6 and world[:, 0].max() < 870290.5 + 1.6
    image = project_cloud(house, fp)
    assert image.crs == house.crs
    # the roof ridge stands 4.4 m high: 384 rows of 2 cm would cut it; 448 hold it
    assert image.height == 448 and image.pixel_size == 0.02
    first_turn = np.argmax(image.rotation > 0, axis=0)
    expected = np.rint((image.guide - 0.01) / 0.02)
    assert np.array_equal(first_turn, expected)  # every column turns at its guide: no cut
    assert np.abs(image.rotation.sum(axis=0) - np.pi).max() < 1e-5
    assert image.mask.sum() > 200
    out = reproject(image)
    assert len(out) == image.mask.sum()
    dist, _ = cKDTree(world).query(out.world())
    # every reprojected point is one of the house's points, to within a pixel or two
    assert np.median(dist) < 0.02 and dist.mean() < 0.05


def test_deshadow_match_and_mask():
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    from shapes import footprint_for, wall_along_curve

    from pirqa.mcop import parse_footprint

    line = np.array([[0.0, 0.0], [4.0, 0.0]])
    cloud = wall_along_curve(line, thickness=0.5, height=1.8, seed=3)
    shadow = (cloud.xyz[:, 0] > 1.0) & (cloud.xyz[:, 0] < 2.0) & (cloud.xyz[:, 2] < 1.0)
    cloud.colors[shadow] *= 0.35
    cloud.extra["shadow"] = shadow
    image = project_cloud(cloud, parse_footprint(footprint_for(line, cloud.origin)))
    flags = image.shadow
    assert flags.sum() > 100
    lit = image.mask & ~flags
    before = abs(image.rgb[:, flags].mean() - image.rgb[:, lit].mean())
    fixed = deshadow(image, method="match")
    after = abs(fixed.rgb[:, flags].mean() - fixed.rgb[:, lit].mean())
    assert after < 0.25 * before
    assert np.array_equal(fixed.mask, image.mask)
    masked = deshadow(image, method="mask")
    assert not masked.mask[flags].any()
    assert masked.mask.sum() == image.mask.sum() - flags.sum()
