"""The projection's Numba kernels on small hand-made inputs: gap filling and channel
composition, non-finite points wherever they are, per-column extremes."""

import numpy as np
import pytest
from shapes import footprint_for, wall_along_curve

from pirqa.errors import PirqaInputError
from pirqa.mcop import _kernels, parse_footprint, project_cloud
from pirqa.mcop import project as mcop_project

STRAIGHT = np.array([[0.0, 0.0], [4.0, 0.0]])


def _compose(depth, index, bounds, colors, *, fill=True, shadow=None):
    h, w = depth.shape
    channels = np.full((5, h, w), -7.0, dtype=np.float32)  # anything left unwritten shows
    mask = np.zeros((h, w), dtype=bool)
    flags = np.zeros(1, bool) if shadow is None else shadow
    shadow_out = np.zeros((h, w) if shadow is not None else (1, 1), dtype=bool)
    filled = _kernels.compose_pixels(
        depth, index, _kernels.compose_tiles(np.asarray(bounds)), fill, 5, colors, True,
        flags, shadow is not None, channels, mask, shadow_out)
    return int(filled), channels, mask, shadow_out


def test_compose_fills_a_gap_from_its_nearest_neighbour_within_its_path():
    # two paths of 3 columns; a 3 x 3 block around (1, 1) in path a, (1, 4) in path b
    index = np.full((3, 6), -1, dtype=np.int32)
    depth = np.full((3, 6), np.inf, dtype=np.float32)
    index[:, 0:3] = [[0, 1, 2], [3, -1, 4], [5, 6, 7]]
    depth[:, 0:3] = [[0.9, 0.8, 0.7], [0.6, np.inf, 0.5], [0.4, 0.3, 0.35]]
    # path b: (1, 3), its first column, has 4 observed neighbours inside its path and 3 more
    # in path a's last column, which must not count; (1, 4) has 4
    index[0, 3], index[0, 4], index[2, 3], index[2, 4] = 8, 9, 10, 11
    depth[0, 3], depth[0, 4], depth[2, 3], depth[2, 4] = 0.2, 0.2, 0.2, 0.2
    colors = np.arange(12 * 3, dtype=np.float32).reshape(12, 3) / 100
    before = index.copy(), depth.copy()
    filled, ch, mask, _ = _compose(depth, index, [0, 3, 6], colors)
    assert filled == 1
    assert mask[1, 1] and not mask[1, 3] and not mask[1, 4]
    assert ch[3, 1, 1] == np.float32(0.3)  # the nearest of its 8 neighbours: point 6
    assert np.allclose(ch[0:3, 1, 1], colors[6])
    # observed pixels keep their own point; the z-buffer is left as it was
    assert np.allclose(ch[0:3, 0, 2], colors[2]) and ch[3, 0, 2] == np.float32(0.7)
    assert np.array_equal(before[0], index) and np.array_equal(before[1], depth)
    # every pixel is written: empty ones are colour 0, depth inf
    assert not (ch[:4] == -7.0).any()
    assert np.isinf(ch[3, 1, 4]) and (ch[0:3, 1, 4] == 0).all()
    assert mask.sum() == 8 + 1 + 4


def test_compose_without_filling_and_with_shadow_flags():
    index = np.array([[0, -1], [1, 2]], dtype=np.int32)
    depth = np.array([[1.0, np.inf], [2.0, 3.0]], dtype=np.float32)
    colors = np.ones((3, 3), dtype=np.float32)
    filled, ch, mask, shadow = _compose(depth, index, [0, 2], colors, fill=False,
                                        shadow=np.array([True, False, True]))
    assert filled == 0 and not mask[0, 1]
    assert shadow.tolist() == [[True, False], [False, True]]
    assert np.array_equal(ch[3], depth)


def _wall():
    cloud = wall_along_curve(STRAIGHT, thickness=0.5, height=1.5)
    return cloud, parse_footprint(footprint_for(STRAIGHT, cloud.origin))


def test_kernel_counts_non_finite_points_it_is_given():
    cloud, fp = _wall()
    cam = mcop_project.plan_camera(cloud, fp)
    xyz = cloud.xyz.copy()
    xyz[5, 2] = np.nan  # on the wall, height unknown
    xyz[7, 0] = np.inf  # out of any lookup's reach
    with pytest.raises(PirqaInputError, match="2 points have NaN or infinite"):
        mcop_project.project_kernel(xyz, cam)


def test_a_nan_outside_the_estimates_sample_is_still_refused(monkeypatch):
    cloud, fp = _wall()
    monkeypatch.setattr(mcop_project, "_ESTIMATE_POINTS", 1000)  # sample every k-th point
    stride = -(-len(cloud) // 1000)
    assert stride > 1
    xyz = cloud.xyz.copy()
    xyz[stride + 1, 1] = np.nan  # between two sampled points
    cloud.xyz = xyz
    with pytest.raises(PirqaInputError, match="1 points have NaN"):
        project_cloud(cloud, fp)
    xyz[stride, 1] = np.nan  # and one the sample reads: refused before the estimates
    with pytest.raises(PirqaInputError, match="2 points have NaN"):
        project_cloud(cloud, fp)


def test_column_extreme():
    col = np.array([0, 0, 2, 2, 1])
    values = np.array([3.0, 1.0, 5.0, 7.0, 9.0])
    keep = np.array([True, True, True, True, False])
    assert _kernels.column_extreme(col, values, keep, 4, False).tolist() == \
        [1.0, np.inf, 5.0, np.inf]
    assert _kernels.column_extreme(col, values, keep, 4, True).tolist() == \
        [3.0, -np.inf, 7.0, -np.inf]
