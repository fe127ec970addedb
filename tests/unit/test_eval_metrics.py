"""Known answers of the evaluation metrics: MAE, PSNR, SSIM, Chamfer P/C/CD and FID."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from wall_arrays import wall_image

from pirqa.errors import PirqaInputError
from pirqa.evaluation.metrics import (
    PSNR_CAP,
    InceptionFeatures,
    chamfer,
    depth_range,
    fid,
    frechet_distance,
    mae,
    normalise_depth,
    psnr,
    ssim,
    ssim_map,
)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _image(seed: int = 0, shape=(3, 24, 32)) -> np.ndarray:
    return np.random.default_rng(seed).random(shape)


def test_identical_images_score_perfectly():
    a = _image()
    assert mae(a, a) == 0.0
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert psnr(a, a) == PSNR_CAP


def test_mae_and_psnr_known_answers():
    a = np.full((3, 8, 8), 0.5)
    b = a + 0.1  # every pixel off by 0.1: MAE 0.1, MSE 0.01, PSNR 20 dB
    assert mae(b, a) == pytest.approx(0.1)
    assert psnr(b, a) == pytest.approx(20.0)
    region = np.zeros((8, 8), bool)
    region[2:4, 2:4] = True
    c = a.copy()
    c[:, ~region] = 0.0  # errors outside the region do not count
    assert mae(c, a, region) == 0.0
    c[0, 2, 2] = 0.9  # one of 4 x 3 values off by 0.4
    assert mae(c, a, region) == pytest.approx(0.4 / 12)
    assert np.isnan(mae(a, a, np.zeros((8, 8), bool)))


def test_ssim_of_constant_images_is_the_luminance_term():
    # flat images have no variance: SSIM = (2 ab + c1) / (a^2 + b^2 + c1) everywhere
    a, b = np.full((20, 20), 0.3), np.full((20, 20), 0.6)
    c1 = (0.01 * 1.0) ** 2
    expected = (2 * 0.3 * 0.6 + c1) / (0.3 ** 2 + 0.6 ** 2 + c1)
    np.testing.assert_allclose(ssim_map(a, b), expected, rtol=1e-9)


def test_ssim_falls_with_noise():
    a = _image(shape=(1, 40, 40))
    rng = np.random.default_rng(1)
    scores = [ssim(np.clip(a + s * rng.normal(size=a.shape), 0, 1), a) for s in (0.02, 0.1, 0.3)]
    assert 1.0 > scores[0] > scores[1] > scores[2]


def test_shape_mismatch_is_an_input_error():
    with pytest.raises(PirqaInputError):
        mae(np.zeros((3, 4, 4)), np.zeros((3, 4, 5)))


def test_depth_normalisation_uses_the_observed_span():
    depth = np.linspace(1.0, 3.0, 101).reshape(1, 101)
    mask = np.ones_like(depth, bool)
    depth[0, 0], mask[0, 0] = np.inf, False
    lo, hi = depth_range(depth, mask)
    assert 1.0 < lo < 1.1 and 2.9 < hi < 3.0
    out = normalise_depth(depth, lo, hi)
    assert out[0, 0] == 0.0 and out.min() >= 0.0 and out.max() == 1.0


def test_chamfer_of_a_shifted_cloud_is_the_shift():
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(8.0)), -1).reshape(-1, 2)
    truth = np.column_stack([g, np.zeros(len(g))])  # a 1 m grid in a plane
    shift = 0.07
    pred = truth + [0.0, 0.0, shift]  # moved off the plane by less than the grid spacing
    cd = chamfer(pred, truth)
    assert cd["P"] == pytest.approx(shift) and cd["C"] == pytest.approx(shift)
    assert cd["CD"] == pytest.approx(2 * shift)
    # a prediction covering half the truth: precise (P = 0) but poor coverage
    half = truth[truth[:, 0] < 5]
    cd = chamfer(half, truth)
    assert cd["P"] == 0.0 and cd["C"] == pytest.approx(np.mean([1, 2, 3, 4, 5]) / 2)
    assert np.isnan(chamfer(np.zeros((0, 3)), truth)["CD"])


def test_fid_low_rank_formula_matches_the_gaussian_formula():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 64))
    b = 1.5 * rng.normal(size=(45, 64)) + 0.3
    general = frechet_distance(a.mean(0), np.cov(a, rowvar=False), b.mean(0),
                               np.cov(b, rowvar=False))
    assert fid(a, b) == pytest.approx(general, rel=1e-6)
    v = rng.normal(size=64)
    assert fid(a, a + v) == pytest.approx(float(v @ v), rel=1e-6)  # same spread: |shift|^2
    assert fid(a, a) == pytest.approx(0.0, abs=1e-8)
    big = rng.normal(size=(80, 16))  # more samples than dimensions: the general path
    assert fid(big, big + 1.0) == pytest.approx(16.0, rel=1e-6)


def test_inception_fid_is_zero_on_itself_and_larger_for_another_set():
    ch, mask = wall_image(48, 200, seed=3)
    walls = np.stack([ch[:3, 8:40, x:x + 32] for x in range(0, 160, 32)])  # (5, 3, 32, 32)
    other = np.random.default_rng(0).random(walls.shape)  # noise, not masonry
    features = InceptionFeatures()
    fa, fb = features(walls), features(other)
    assert fa.shape == (5, 2048) and np.isfinite(fa).all()
    assert not features.model.training  # BN on running statistics
    assert fid(fa, fa) == pytest.approx(0.0, abs=1e-6)
    assert fid(fa, fb) > 10.0
    np.testing.assert_allclose(features(walls[:2]), fa[:2], rtol=1e-4, atol=1e-5)
