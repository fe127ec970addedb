"""Course quilting (pirqa.quilt): restored colours are observed pixels of the same rows."""

from __future__ import annotations

import numpy as np
import pytest

from pirqa.evaluation.baselines import opencv_inpaint, patchmatch_colour
from pirqa.quilt import course_quilt


def courses(h=96, w=480, seed=0, joints=True):
    """Masonry-like colour: each row band (a course) has its own hue, stones along it of
    random shade separated by dark joints; rows mean height, as in an MCOP image."""
    rng = np.random.default_rng(seed)
    rgb = np.zeros((3, h, w), np.float32)
    r = 0
    while r < h:
        ch = int(rng.integers(6, 14))
        hue = rng.uniform(0.2, 0.9, 3)
        c = 0
        while c < w:
            cw = int(rng.integers(8, 20))
            rgb[:, r:r + ch, c:c + cw] = (hue * rng.uniform(0.6, 1.0))[:, None, None]
            if joints:
                rgb[:, r:r + ch, c + cw - 1:c + cw] = 0.1  # vertical joint
            c += cw
        if joints:
            rgb[:, min(r + ch - 1, h - 1)] = 0.1  # bed joint
        r += ch
    return rgb


def spread(rgb, region):
    from pirqa.evaluation.heldout import local_spread

    return float(local_spread(rgb)[region].mean())


def test_every_restored_pixel_is_an_observed_pixel_of_its_own_row():
    rgb = courses()
    known = np.ones(rgb.shape[1:], bool)
    known[:40, 150:330] = False  # an eroded top in the middle of the wall
    out = course_quilt(rgb, known)
    assert np.array_equal(out[:, known], rgb[:, known])  # the evidence, bit for bit
    hole = ~known
    for r in np.flatnonzero(hole.any(axis=1)):
        observed = {tuple(v) for v in rgb[:, r, known[r]].T}
        restored = [tuple(v) for v in out[:, r, hole[r]].T]
        assert all(v in observed for v in restored), f"row {r} got a colour not of its row"
    # PatchMatch (whole-image search, patch voting) does not keep rows: the property above
    # is what course quilting adds
    pm = patchmatch_colour(rgb, known)
    foreign = sum(tuple(pm[:, r, c]) not in {tuple(v) for v in rgb[:, r, known[r]].T}
                  for r, c in zip(*np.nonzero(hole), strict=True))
    assert foreign > 0.2 * hole.sum()
    assert np.array_equal(course_quilt(rgb, known), out)  # seeded: the same fill again
    assert not np.array_equal(course_quilt(rgb, known, seed=1), out)


def test_it_keeps_the_site_contrast_where_a_smooth_fill_goes_flat():
    rgb = courses(seed=3)
    known = np.ones(rgb.shape[1:], bool)
    known[:50, 60:200] = False
    known[:30, 300:420] = False
    hole = ~known
    ch = np.concatenate([rgb, np.ones((1,) + known.shape, np.float32),
                         np.zeros((1,) + known.shape, np.float32)])
    telea = opencv_inpaint(ch, known)[:3]
    truth = spread(rgb, hole)
    assert 0.7 < spread(course_quilt(rgb, known), hole) / truth < 1.3
    assert spread(telea, hole) / truth < 0.5
    # colours: the restored mean is the same rows' mean, not a blend towards grey
    bias = np.abs(course_quilt(rgb, known)[:, hole].mean(1) - rgb[:, hole].mean(1)).max()
    assert bias * 255 < 12


def test_sampling_gaps_are_filled_from_their_neighbours_not_quilted():
    # single unobserved pixels inside observed stone (a scan's sampling gaps) keep the
    # stone's colour; quilting them (gap=0) drops other stones' colours into them
    rgb = courses(seed=5, joints=False)
    rng = np.random.default_rng(1)
    known = rng.random(rgb.shape[1:]) > 0.08
    known[:, :2] = known[:, -2:] = True
    gaps = ~known
    near = np.abs(course_quilt(rgb, known) - rgb)[:, gaps].mean()
    quilted = np.abs(course_quilt(rgb, known, gap=0) - rgb)[:, gaps].mean()
    assert near < 0.5 * quilted


def test_rows_observed_nowhere_fall_back_and_bad_shapes_are_refused():
    rgb = courses(h=48, w=200, seed=7)
    known = np.ones(rgb.shape[1:], bool)
    known[:10] = False  # the top ten rows are observed in no column
    out = course_quilt(rgb, known)
    assert np.isfinite(out).all() and np.array_equal(out[:, known], rgb[:, known])
    left = course_quilt(rgb, known, fallback=False)
    assert np.isnan(left[:, :10]).all() and np.isfinite(left[:, 10:]).all()
    with pytest.raises(ValueError, match="must agree"):
        course_quilt(rgb, known[:, :-1])
    with pytest.raises(ValueError, match="overlap"):
        course_quilt(rgb, known, block=8, overlap=8)
