"""The training losses of paper §3.2 as small pure functions, and DiffAugment.

``L = L_adv + lambda_cons L_cons + lambda_reg L_reg + lambda_sim L_sim``

Logits are ``(B, N)`` (or any shape: they are averaged); images are ``(B, C, H, W)`` in the
network space of :mod:`pirqa.model` (channels R, G, B, depth, rotation).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

GAN_LOSSES = ("hinge", "nonsat")


def _check_kind(kind: str) -> None:
    if kind not in GAN_LOSSES:
        raise ValueError(f"unknown GAN loss {kind!r}; choose one of {GAN_LOSSES}")


def d_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor, kind: str = "hinge"
           ) -> torch.Tensor:
    """Discriminator loss ``L_D``: real windows up, fake windows down.

    ``hinge``: ``E[relu(1 - D(real))] + E[relu(1 + D(fake))]`` (Projected GAN's choice).
    ``nonsat``: ``E[softplus(-D(real))] + E[softplus(D(fake))]``, the logistic loss the
    paper writes as ``log`` terms.
    """
    _check_kind(kind)
    if kind == "hinge":
        return F.relu(1.0 - real_logits).mean() + F.relu(1.0 + fake_logits).mean()
    return F.softplus(-real_logits).mean() + F.softplus(fake_logits).mean()


def g_adv_loss(fake_logits: torch.Tensor, kind: str = "hinge") -> torch.Tensor:
    """Generator adversarial loss ``L_adv`` on the observed windows of the completion."""
    _check_kind(kind)
    if kind == "hinge":
        return -fake_logits.mean()
    return F.softplus(-fake_logits).mean()  # non-saturating: -log sigmoid(D(fake))


def consistency_loss(out: torch.Tensor, inp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``L_cons``: mean squared error on the known pixels.

    The paper writes ``||(O - I) * M||_2``; we square it and divide by the number of known
    values so that its scale does not depend on the image size or on how much is known.

    Parameters
    ----------
    out, inp : (B, C, H, W)
        Prediction (before compositing, or it would be zero by construction) and input.
    mask : (B, 1, H, W) or (B, H, W)
        1 where the pixel is known.
    """
    if mask.dim() == 3:
        mask = mask[:, None]
    mask = mask.to(out.dtype).expand_as(out)
    return ((out - inp) ** 2 * mask).sum() / mask.sum().clamp_min(1.0)


def hidden_consistency_loss(out: torch.Tensor, inp: torch.Tensor, region: torch.Tensor, *,
                            kind: str = "l1") -> torch.Tensor:
    """``L_cons`` on the pixels the generator was not shown: known in the input, hidden from C.

    The composite keeps every pixel C saw, so only the hidden ones teach it anything; an
    ``L_cons`` over all known pixels spends most of its weight where the answer is given.
    Colour and depth count alike (mean over the channels given).

    Parameters
    ----------
    out, inp : (B, C, H, W)
    region : (B, 1, H, W) or (B, H, W), 1 where the pixel is known and was hidden.
    kind : ``l1`` (median-seeking: sharper edges) or ``l2``.
    """
    if region.dim() == 3:
        region = region[:, None]
    region = region.to(out.dtype).expand_as(out)
    err = (out - inp).abs() if kind == "l1" else (out - inp) ** 2
    return (err * region).sum() / region.sum().clamp_min(1.0)


def local_std(x: torch.Tensor, size: int = 5) -> torch.Tensor:
    """Standard deviation in ``size x size`` neighbourhoods, per channel: (B, C, H, W)."""
    pad = size // 2
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    mean = F.avg_pool2d(xp, size, stride=1)
    sq = F.avg_pool2d(xp * xp, size, stride=1)
    return (sq - mean * mean).clamp_min(1e-8).sqrt()


def spread_loss(out: torch.Tensor, truth: torch.Tensor, region: torch.Tensor,
                size: int = 5) -> torch.Tensor:
    """Local spread term: the completion's colour variation in small neighbourhoods of the
    hidden pixels against the truth's, so a flat fill (spread 0) is penalised even where its
    mean is right. L1 between the ``size x size`` standard deviations, on ``region``.

    out, truth : (B, 3, H, W) colour; region : (B, 1, H, W).
    """
    if region.dim() == 3:
        region = region[:, None]
    region = region.to(out.dtype).expand_as(out)
    diff = (local_std(out, size) - local_std(truth, size)).abs()
    return (diff * region).sum() / region.sum().clamp_min(1.0)


def rotation_regularity_loss(rot: torch.Tensor, theta: float = math.pi) -> torch.Tensor:
    """``L_reg``: mean over columns of ``(sum_j rot[i, j] - theta)^2``.

    Each column's turns must add up to the total turn of the camera (pi: up one face, over
    the top, down the other side), or the reprojected surface does not close.

    Parameters
    ----------
    rot : (B, H, W) or (B, 1, H, W)
        Rotation channel in radians; rows ``j`` along ``H``, columns ``i`` along ``W``.
    """
    if rot.dim() == 4:
        rot = rot[:, 0]
    return ((rot.sum(dim=1) - theta) ** 2).mean()


def gram_matrix(features: torch.Tensor) -> torch.Tensor:
    """Gram matrix ``(B, C, C)`` of ``(B, C, h, w)`` features, averaged over positions.

    Dividing by ``h * w`` makes windows of different sizes comparable.
    """
    b, c, h, w = features.shape
    f = features.reshape(b, c, h * w)
    return f @ f.transpose(1, 2) / (h * w)


def similarity_loss(features_a: Sequence[torch.Tensor], features_b: Sequence[torch.Tensor]
                    ) -> torch.Tensor:
    """``L_sim``: texture distance between two windows, summed over feature layers.

    For each layer the mean squared difference of the Gram matrices (Gatys et al. 2015;
    squared, so the gradient stays finite when the windows already agree).

    Parameters
    ----------
    features_a, features_b : sequences of (B, C_l, h_l, w_l)
        Deep features (VGG19 relu*_1) of the two windows of each pair.
    """
    if len(features_a) != len(features_b) or not features_a:
        raise ValueError("need the same, non-zero number of feature layers for both windows")
    total = features_a[0].new_zeros(())
    for fa, fb in zip(features_a, features_b, strict=True):
        total = total + ((gram_matrix(fa) - gram_matrix(fb)) ** 2).mean()
    return total


# ---------------------------------------------------------------------------------------------
# DiffAugment (Zhao et al. 2020): the same differentiable augmentation on real and fake
# ---------------------------------------------------------------------------------------------

DEFAULT_POLICY = ("color", "translation", "cutout")


def diff_augment(x: torch.Tensor, policy: Sequence[str] = DEFAULT_POLICY, *,
                 generator: torch.Generator | None = None, translation: float = 0.125,
                 cutout: float = 0.5) -> torch.Tensor:
    """Differentiable augmentation for the discriminator's inputs.

    ``color`` (brightness, saturation, contrast) acts on the colour channels 0..2 only: depth
    and rotation are geometry and a random offset would change their meaning. ``translation``
    (by up to ``translation`` of the size, zero fill) and ``cutout`` (a zeroed square of
    ``cutout`` of the size) act on all channels. Random numbers come from ``generator`` (on
    the CPU) so training is reproducible.

    x : (B, C, H, W) with C >= 3  ->  (B, C, H, W)
    """
    for name in policy:
        if name == "color":
            x = _augment_color(x, generator)
        elif name == "translation":
            x = _augment_translation(x, generator, translation)
        elif name == "cutout":
            x = _augment_cutout(x, generator, cutout)
        else:
            raise ValueError(f"unknown augmentation {name!r}")
    return x


def _rand(generator: torch.Generator | None, x: torch.Tensor, *shape: int) -> torch.Tensor:
    return torch.rand(*shape, generator=generator).to(device=x.device, dtype=x.dtype)


def _augment_color(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    b = x.shape[0]
    rgb, rest = x[:, :3], x[:, 3:]
    rgb = rgb + (_rand(generator, x, b, 1, 1, 1) - 0.5)  # brightness
    mean = rgb.mean(dim=1, keepdim=True)
    rgb = (rgb - mean) * (_rand(generator, x, b, 1, 1, 1) * 2.0) + mean  # saturation
    mean = rgb.mean(dim=(1, 2, 3), keepdim=True)
    rgb = (rgb - mean) * (_rand(generator, x, b, 1, 1, 1) + 0.5) + mean  # contrast
    return torch.cat([rgb, rest], dim=1)


def _augment_translation(x: torch.Tensor, generator: torch.Generator | None, ratio: float
                         ) -> torch.Tensor:
    b, _, h, w = x.shape
    sy, sx = int(h * ratio + 0.5), int(w * ratio + 0.5)
    ty = (_rand(generator, x, b) * (2 * sy + 1)).long().clamp_max(2 * sy) - sy  # (B,) in [-s, s]
    tx = (_rand(generator, x, b) * (2 * sx + 1)).long().clamp_max(2 * sx) - sx
    gy = torch.arange(h, device=x.device)[None, :, None] + ty[:, None, None]  # (B, H, 1)
    gx = torch.arange(w, device=x.device)[None, None, :] + tx[:, None, None]  # (B, 1, W)
    padded = F.pad(x, (1, 1, 1, 1))  # out-of-range reads hit this zero border
    gy = (gy + 1).clamp(0, h + 1).expand(b, h, w)
    gx = (gx + 1).clamp(0, w + 1).expand(b, h, w)
    bi = torch.arange(b, device=x.device)[:, None, None].expand(b, h, w)
    return padded.permute(0, 2, 3, 1)[bi, gy, gx].permute(0, 3, 1, 2)  # (B, C, H, W)


def _augment_cutout(x: torch.Tensor, generator: torch.Generator | None, ratio: float
                    ) -> torch.Tensor:
    b, _, h, w = x.shape
    ch, cw = int(h * ratio + 0.5), int(w * ratio + 0.5)
    y0 = (_rand(generator, x, b) * (h - ch + 1)).long()[:, None, None]  # (B, 1, 1)
    x0 = (_rand(generator, x, b) * (w - cw + 1)).long()[:, None, None]
    yy = torch.arange(h, device=x.device)[None, :, None]
    xx = torch.arange(w, device=x.device)[None, None, :]
    inside = (yy >= y0) & (yy < y0 + ch) & (xx >= x0) & (xx < x0 + cw)  # (B, H, W)
    return x * (~inside)[:, None].to(x.dtype)
