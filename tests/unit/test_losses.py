"""Known answers for the losses and properties of DiffAugment."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pirqa.losses import (
    consistency_loss,
    d_loss,
    diff_augment,
    g_adv_loss,
    gram_matrix,
    rotation_regularity_loss,
    similarity_loss,
)
from pirqa.model import VGG19Features


def test_hinge_losses_known_answers():
    confident_real, confident_fake = torch.full((2, 5), 2.0), torch.full((2, 5), -2.0)
    assert d_loss(confident_real, confident_fake, "hinge").item() == 0.0
    assert d_loss(torch.zeros(3, 4), torch.zeros(3, 4), "hinge").item() == 2.0
    assert d_loss(torch.tensor([[0.5]]), torch.tensor([[0.25]]), "hinge").item() == 0.5 + 1.25
    assert g_adv_loss(torch.tensor([[1.0, 3.0]]), "hinge").item() == -2.0


def test_nonsaturating_losses_known_answers():
    zero = torch.zeros(2, 3)
    assert d_loss(zero, zero, "nonsat").item() == pytest.approx(2 * math.log(2))
    assert g_adv_loss(zero, "nonsat").item() == pytest.approx(math.log(2))
    big = torch.full((1, 1), 30.0)
    assert d_loss(big, -big, "nonsat").item() < 1e-10
    with pytest.raises(ValueError):
        d_loss(zero, zero, "wasserstein")


def test_consistency_loss_is_zero_when_known_pixels_are_reproduced():
    inp = torch.randn(2, 5, 8, 12)
    mask = torch.rand(2, 1, 8, 12) > 0.5
    out = torch.where(mask, inp, torch.randn_like(inp) * 10)  # unknown pixels: anything
    assert consistency_loss(out, inp, mask).item() == 0.0
    assert consistency_loss(inp + 1.0, inp, mask).item() == pytest.approx(1.0)
    assert consistency_loss(inp + 3.0, inp, mask[:, 0]).item() == pytest.approx(9.0)


def test_rotation_regularity_is_zero_on_a_valid_rotation_channel():
    h, w = 16, 7
    rot = torch.zeros(3, h, w)
    rot[:, 5:9] = math.pi / 4  # the column turns a quarter turn ... four times: pi
    assert rotation_regularity_loss(rot).item() == pytest.approx(0.0, abs=1e-10)
    assert rotation_regularity_loss(torch.full((1, 1, h, w), math.pi / h)).item() == \
        pytest.approx(0.0, abs=1e-10)
    rot[:, 0, :] += 0.5  # every column now turns pi + 0.5
    assert rotation_regularity_loss(rot).item() == pytest.approx(0.25, rel=1e-5)
    rot[:, 0, 0] += 1.0  # one column of seven off by 1.5 instead
    assert rotation_regularity_loss(rot).item() == pytest.approx((6 * 0.25 + 2.25) / 7, rel=1e-5)


def test_gram_matrix_known_answer():
    f = torch.tensor([[1.0, 2.0], [3.0, 4.0]]).reshape(1, 2, 1, 2)
    expected = torch.tensor([[1 + 4, 3 + 8], [3 + 8, 9 + 16]]) / 2.0
    torch.testing.assert_close(gram_matrix(f)[0], expected)


def test_similarity_loss_zero_for_identical_windows_and_grows_with_texture_change():
    vgg = VGG19Features(depth=3)
    yy, xx = np.mgrid[0:32, 0:64]
    stripes = torch.from_numpy(0.5 + 0.4 * np.sin(xx / 2.0)).float().expand(1, 3, 32, 64)
    left, right = stripes[..., :32], stripes[..., 32:]  # same texture, shifted
    flat = torch.full((1, 3, 32, 32), 0.5)
    fa = vgg(left)
    assert similarity_loss(fa, vgg(left.clone())).item() == 0.0
    same_texture = similarity_loss(fa, vgg(right)).item()
    different = similarity_loss(fa, vgg(flat)).item()
    assert different > 10 * same_texture
    assert similarity_loss(vgg(flat), fa).item() == pytest.approx(different, rel=1e-5)
    x = left.clone().requires_grad_(True)
    similarity_loss(vgg(x), vgg(flat)).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def test_diff_augment_is_seeded_differentiable_and_keeps_shapes():
    x = torch.rand(4, 5, 16, 24, requires_grad=True)
    a = diff_augment(x, generator=_gen(1))
    assert a.shape == x.shape
    torch.testing.assert_close(a, diff_augment(x, generator=_gen(1)))
    assert not torch.equal(a, diff_augment(x, generator=_gen(2)))
    a.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_color_augmentation_leaves_geometry_channels_alone():
    x = torch.rand(3, 5, 8, 8)
    a = diff_augment(x, ("color",), generator=_gen(0))
    assert torch.equal(a[:, 3:], x[:, 3:])
    assert not torch.equal(a[:, :3], x[:, :3])


def test_translation_shifts_with_zero_fill_and_cutout_zeroes_a_quarter():
    x = torch.ones(64, 2, 16, 16)
    t = diff_augment(x, ("translation",), generator=_gen(0))
    zero_rows = (t[:, 0].sum(dim=2) == 0).sum(dim=1)  # rows shifted out, per sample
    zero_cols = (t[:, 0].sum(dim=1) == 0).sum(dim=1)
    assert zero_rows.max() <= 2 and zero_cols.max() <= 2  # at most 1/8 of 16
    assert (zero_rows + zero_cols).sum() > 0
    assert set(t.unique().tolist()) <= {0.0, 1.0}
    # a shift moves content: a ramp stays a ramp where it is not zero-filled
    ramp = torch.arange(16.0).expand(1, 1, 16, 16).repeat(8, 3, 1, 1)
    moved = diff_augment(ramp, ("translation",), generator=_gen(3))
    diffs = moved[:, 0, 0, 1:] - moved[:, 0, 0, :-1]
    assert torch.all((diffs == 1) | (moved[:, 0, 0, 1:] == 0) | (moved[:, 0, 0, :-1] == 0))
    c = diff_augment(x, ("cutout",), generator=_gen(0))
    assert torch.all((c == 0).float().mean(dim=(1, 2, 3)) == 0.25)  # an 8 x 8 hole of 16 x 16
