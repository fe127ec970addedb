"""Generator, discriminators, inference and checkpoints of pirqa.model (tiny sizes, CPU)."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pirqa.errors import PirqaInputError
from pirqa.model import (
    DiscriminatorConfig,
    EfficientNetLite0Features,
    FFCResBlock,
    FourierUnit,
    Generator,
    GeneratorConfig,
    PatchDiscriminator,
    ProjectedDiscriminator,
    VGG19Features,
    _blend_weights,
    _efficientnet_lite0_state,
    _vgg_normalised_state,
    classical_fill,
    count_parameters,
    denormalise_channels,
    exemplar_fill,
    inpaint,
    load_generator,
    normalise_channels,
    save_generator,
    smooth_fill,
    tile_spans,
)

# no global branch, no classical fill and BatchNorm in eval (the FFC's spectral branch, the
# fill and GroupNorm's statistics all see the whole tile): a purely local network
LOCAL = GeneratorConfig(ngf=8, n_downsampling=3, n_blocks=1, ratio_global=0.0, fill="none",
                        norm="batch")


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def synthetic_image(h: int, w: int, seed: int = 0, missing_top: int | None = None):
    """A wall-like MCOP image: stripes in colour, a gentle depth relief, the top missing."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    ch = np.zeros((5, h, w), np.float32)
    ch[0] = 0.5 + 0.3 * np.sin(xx / 7.0)
    ch[1] = 0.4 + 0.2 * np.cos(yy / 5.0)
    ch[2] = 0.3 + 0.1 * rng.random((h, w))
    ch[3] = 2.0 + 0.1 * np.sin(xx / 11.0) + 0.05 * yy / h
    ch[4] = np.pi / h
    mask = rng.random((h, w)) > 0.3
    mask[(missing_top if missing_top is not None else (2 * h) // 3):] = False
    ch[3][~mask] = np.inf
    return ch, mask


def warm_batchnorm(g: Generator, h: int = 32, w: int = 64) -> Generator:
    """Give BN layers non-trivial running statistics so an untrained net is not ~constant."""
    g.train()
    for m in g.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average
    ch, mask = synthetic_image(h, w)
    x, _ = normalise_channels(ch, mask)
    with torch.no_grad():
        for _ in range(2):
            g(torch.from_numpy(x)[None], torch.from_numpy(mask)[None, None])
    return g.eval()


# --- network space ------------------------------------------------------------------------


def test_normalise_round_trip_on_known_pixels():
    ch, mask = synthetic_image(16, 40)
    x, stats = normalise_channels(ch, mask)
    assert np.all(x[:4][:, ~mask] == 0)  # missing pixels zeroed, except rotation
    np.testing.assert_array_equal(x[4], ch[4])
    back = denormalise_channels(x, stats)
    np.testing.assert_allclose(back[:, mask], ch[:, mask], rtol=1e-5, atol=1e-5)
    known_depth = ch[3][mask]
    assert stats.mean == pytest.approx(known_depth.mean(), rel=1e-5)
    assert abs(x[3][mask].mean()) < 1e-4 and x[3][mask].std() == pytest.approx(1.0, rel=1e-3)


@pytest.mark.parametrize("bad", ["shape", "mask_dtype", "mask_shape", "empty", "rotation"])
def test_bad_inputs_raise_input_error(bad):
    ch, mask = synthetic_image(8, 16)
    if bad == "shape":
        ch = ch[:4]
    elif bad == "mask_dtype":
        mask = mask.astype(np.uint8)
    elif bad == "mask_shape":
        mask = mask[:, :-1]
    elif bad == "empty":
        mask = np.zeros_like(mask)
    else:
        ch[4, 0, 0] = np.nan
    with pytest.raises(PirqaInputError):
        normalise_channels(ch, mask)


# --- Fourier unit against a slow reference --------------------------------------------------


def slow_fourier_unit(x: np.ndarray, weight: np.ndarray, bn: torch.nn.BatchNorm2d) -> np.ndarray:
    """Explicit DFT sums in float64: rfft2 (ortho), 1x1 conv on [real; imag], BN (eval), ReLU,
    then the inverse (ifft over rows, c2r over columns ignoring the imaginary part of the DC
    and Nyquist columns, as pocketfft's c2r does)."""
    c, h, w = x.shape
    wf = w // 2 + 1
    m, n = np.arange(h), np.arange(w)
    k, col = np.arange(h), np.arange(wf)
    ek = np.exp(-2j * np.pi * np.outer(k, m) / h)  # (k, m)
    el = np.exp(-2j * np.pi * np.outer(n, col) / w)  # (n, l)
    spec = np.einsum("km,cmn,nl->ckl", ek, x, el) / np.sqrt(h * w)  # (C, H, W//2+1)
    stacked = np.concatenate([spec.real, spec.imag])  # (2C, H, Wf)
    y = np.einsum("oi,ikl->okl", weight, stacked)
    mean = bn.running_mean.double().numpy()[:, None, None]
    var = bn.running_var.double().numpy()[:, None, None]
    gamma = bn.weight.detach().double().numpy()[:, None, None]
    beta = bn.bias.detach().double().numpy()[:, None, None]
    y = np.maximum((y - mean) / np.sqrt(var + bn.eps) * gamma + beta, 0.0)
    cout = y.shape[0] // 2
    g = y[:cout] + 1j * y[cout:]
    z = np.einsum("mk,ckl->cml", np.conj(ek).T, g) / np.sqrt(h)  # inverse over rows
    out = np.zeros((cout, h, w))
    for lcol in range(wf):
        phase = np.exp(2j * np.pi * lcol * n / w)  # (W,)
        term = z[:, :, lcol:lcol + 1] * phase
        if lcol == 0 or (w % 2 == 0 and lcol == w // 2):
            out += z[:, :, lcol:lcol + 1].real * phase.real
        else:
            out += 2 * term.real
    return out / np.sqrt(w)


@pytest.mark.parametrize("shape", [(6, 8), (5, 7), (4, 10)])
def test_fourier_unit_matches_slow_reference(shape):
    h, w = shape
    fu = FourierUnit(3, 2, norm="batch")  # the first architecture's BN, whose eval is explicit
    with torch.no_grad():  # non-trivial BN statistics and affine parameters
        fu.bn.running_mean.uniform_(-0.3, 0.3)
        fu.bn.running_var.uniform_(0.5, 2.0)
        fu.bn.weight.uniform_(0.5, 1.5)
        fu.bn.bias.uniform_(-0.2, 0.2)
    fu.eval()
    x = torch.randn(1, 3, h, w)
    fast = fu(x)[0].detach().double().numpy()
    slow = slow_fourier_unit(x[0].double().numpy(), fu.conv.weight[:, :, 0, 0].detach().double()
                             .numpy(), fu.bn)
    assert fast.shape == (2, h, w)
    np.testing.assert_allclose(fast, slow, atol=1e-5)


# --- FFC blocks and the generator ---------------------------------------------------------


@pytest.mark.parametrize("ratio", [0.0, 0.5, 0.75, 1.0])
def test_ffc_res_block_keeps_branch_shapes(ratio):
    block = FFCResBlock(16, ratio)
    cg = int(16 * ratio)
    x_l = torch.randn(2, 16 - cg, 8, 12) if cg < 16 else None
    x_g = torch.randn(2, cg, 8, 12) if cg > 0 else None
    y_l, y_g = block((x_l, x_g))
    assert (y_l is None) == (x_l is None) and (y_g is None) == (x_g is None)
    for a, b in ((x_l, y_l), (x_g, y_g)):
        if a is not None:
            assert b.shape == a.shape and torch.isfinite(b).all()


def _corner_effect(config: GeneratorConfig, h: int, w: int) -> float:
    g = warm_batchnorm(Generator(config), h, w)
    with torch.no_grad():  # a residual head that is not zero: the network's own reach
        g.head.weight.normal_(0, 0.1)
    x = torch.rand(1, 5, h, w)
    mask = torch.ones(1, 1, h, w)
    x2 = x.clone()
    x2[:, :, :4, :4] += 3.0  # change the top-left corner
    with torch.no_grad():
        a, b = g.predict(x, mask), g.predict(x2, mask)
    return float((a[:, :4, -4:, -4:] - b[:, :4, -4:, -4:]).abs().max())  # bottom-right corner


def test_ffc_receptive_field_is_image_wide():
    # the FFC generator feels a corner in the opposite corner; the same net without the global
    # branch cannot (its receptive field is ~70 px, the image 320 px wide)
    assert _corner_effect(GeneratorConfig.named("tiny"), 32, 320) > 1e-4
    assert _corner_effect(LOCAL, 32, 320) == 0.0


@pytest.mark.parametrize("width", [1, 7, 37, 100, 129])
def test_generator_any_width_keeps_known_pixels(width):
    g = Generator(GeneratorConfig.named("tiny")).eval()
    x = torch.randn(2, 5, 16, width)
    mask = torch.rand(2, 1, 16, width) > 0.4
    with torch.no_grad():
        y = g(x, mask)
    assert y.shape == x.shape and torch.isfinite(y).all()
    known = mask.expand_as(x)
    assert torch.equal(y[known], x[known])


def test_parameter_counts():
    base = count_parameters(Generator(GeneratorConfig.named("base")))
    tiny = count_parameters(Generator(GeneratorConfig.named("tiny")))
    # LaMa-fourier (~27 M) plus the U-Net skip fusions (~1.5 M) and the fill's 4 input channels
    assert 28_000_000 < base < 29_000_000
    assert tiny < 1_000_000  # a few MB on disk


def test_untrained_generator_returns_the_guide_rotation():
    g = Generator(GeneratorConfig(ngf=8, n_blocks=1, predict_rotation=True)).eval()
    x = torch.randn(1, 5, 16, 24)
    with torch.no_grad():
        assert torch.equal(g.predict(x, torch.zeros(1, 1, 16, 24))[:, 4], x[:, 4])
    frozen = Generator(GeneratorConfig(ngf=8, n_blocks=1, predict_rotation=False)).eval()
    with torch.no_grad():
        frozen.head.weight.normal_()
        frozen.head.bias.normal_()
        assert torch.equal(frozen.predict(x, torch.zeros(1, 1, 16, 24))[:, 4], x[:, 4])


def test_untrained_generator_returns_the_classical_fill():
    # the residual head starts at zero: before any training the generator is Telea on depth
    # and the smooth fill on colour, so training starts from a classical fill, not from noise
    g = Generator(GeneratorConfig.named("tiny")).eval()
    ch, mask = synthetic_image(32, 64)
    x, _ = normalise_channels(ch, mask)
    xt, mt = torch.from_numpy(x)[None], torch.from_numpy(mask)[None, None].float()
    with torch.no_grad():
        pred = g.predict(xt, mt)
    fill = classical_fill(xt, mt, "telea_depth")
    torch.testing.assert_close(pred[:, 3], fill[:, 3])
    torch.testing.assert_close(pred[:, :3], fill[:, :3].clamp(0, 1))
    assert float(fill[0, 3][~torch.from_numpy(mask)].std()) > 0  # not a constant fill


def test_patchmatch_fill_copies_the_texture_a_smooth_fill_loses():
    # an exemplar fill: a hole in a checkerboard is filled with checkerboard-like contrast
    # (patches copied from the observed pixels), where the harmonic fill goes flat grey
    h, w = 64, 96
    yy, xx = np.mgrid[0:h, 0:w]
    board = (((yy // 4) + (xx // 4)) % 2).astype(np.float32)
    rgb = torch.from_numpy(np.stack([board, 0.5 * board, 1.0 - board]))[None]
    known = np.ones((h, w), bool)
    known[20:44, 30:66] = False
    mt = torch.from_numpy(known)[None, None].float()
    pm = exemplar_fill(rgb * mt, mt)
    flat = smooth_fill(rgb * mt, mt)
    hole = torch.from_numpy(~known)
    assert torch.equal(pm[0][:, torch.from_numpy(known)], rgb[0][:, torch.from_numpy(known)])
    assert float(pm[0, 0][hole].std()) > 0.3  # the board's contrast (std 0.5)
    assert float(flat[0, 0][hole].std()) < 0.15
    assert torch.equal(exemplar_fill(rgb * mt, mt), pm)  # seeded: equal inputs, equal fills


@pytest.mark.parametrize("name,kind", [("tiny-patchmatch", "patchmatch"),
                                       ("tiny-course", "course")])
def test_exemplar_generator_tiles_share_one_fill(name, kind):
    # an exemplar config's untrained generator is its fill (exemplar colour, Telea depth);
    # tiled inference slices one whole-image fill, so tiles neither see only their own columns'
    # texture nor blend two different searches: it equals whole-image inference
    config = GeneratorConfig.named(name)
    assert config.fill == kind and config.ngf == GeneratorConfig.named("tiny").ngf
    g = Generator(config).eval()
    ch, mask = synthetic_image(32, 600)
    whole = inpaint(g, ch, mask)
    tiled = inpaint(g, ch, mask, tile=256, overlap=64)
    np.testing.assert_allclose(tiled, whole, atol=1e-5)
    x, _ = normalise_channels(ch, mask)
    xt, mt = torch.from_numpy(x)[None], torch.from_numpy(mask)[None, None].float()
    fill = classical_fill(xt, mt, kind)
    torch.testing.assert_close(fill[:, :3], exemplar_fill(xt[:, :3], mt, kind))
    torch.testing.assert_close(fill[:, 3:], classical_fill(xt, mt, "telea_depth")[:, 3:])


def test_a_low_pass_colour_residual_shifts_colour_but_adds_no_texture():
    # tiny-patchmatch's colour residual is averaged over 16-pixel cells: trained, it may move
    # the exemplar fill's local colour (its bias), but cannot stripe it; with the same weights
    # and the full-resolution residual, the residual itself has pixel-scale texture
    from dataclasses import replace

    low = Generator(GeneratorConfig.named("tiny-patchmatch")).eval()
    with torch.no_grad():
        torch.nn.init.normal_(low.head.weight, std=0.05)
    full = Generator(replace(low.config, colour_lowpass=0)).eval()
    full.load_state_dict(low.state_dict())
    ch, mask = synthetic_image(64, 128)
    ch[:3] = 0.5  # colour away from 0 and 1: no clamping
    ch[3][~mask] = np.inf
    x, _ = normalise_channels(ch, mask)
    xt, mt = torch.from_numpy(x)[None], torch.from_numpy(mask)[None, None].float()
    fill = classical_fill(xt, mt, "patchmatch")
    with torch.no_grad():
        r_low = low.predict(xt, mt, fill)[0, :3] - fill[0, :3]
        r_full = full.predict(xt, mt, fill)[0, :3] - fill[0, :3]

    def roughness(r):  # mean absolute difference between horizontal and vertical neighbours
        return float((r[:, 1:] - r[:, :-1]).abs().mean()
                     + (r[:, :, 1:] - r[:, :, :-1]).abs().mean())

    assert float(r_low.abs().mean()) > 1e-3  # it does shift the colour
    assert roughness(r_low) < 0.2 * roughness(r_full)
    with pytest.raises(PirqaInputError, match="colour_lowpass"):
        GeneratorConfig(colour_lowpass=-1)


def _jacobi_with_pad(u, v_k, m_k, iterations):
    """The relaxation as first written (a padded copy per step): the reference."""
    import torch.nn.functional as F

    for _ in range(iterations):
        p = F.pad(u, (1, 1, 1, 1), mode="replicate")
        avg = 0.25 * (p[..., :-2, 1:-1] + p[..., 2:, 1:-1] + p[..., 1:-1, :-2] + p[..., 1:-1, 2:])
        u = torch.where(m_k > 0, v_k, avg)
    return u


@pytest.mark.parametrize("shape", [(2, 4, 64, 96), (1, 4, 37, 91), (1, 1, 3, 3)])
def test_smooth_fill_relaxes_exactly_like_the_padded_reference(shape):
    # the generator was trained on this fill: a faster relaxation must give the same bits
    g = torch.Generator().manual_seed(sum(shape))
    x = torch.rand(*shape, generator=g)
    known = (torch.rand(shape[0], 1, *shape[2:], generator=g) > 0.7).float()
    v = x * known
    u = torch.full_like(v, 0.5)
    expected = _jacobi_with_pad(torch.where(known > 0, v, u), v, known, 6)
    from pirqa import model

    got = model._relax(torch.where(known > 0, v, u), v, known, 6)
    assert torch.equal(got, expected)


def test_smooth_fill_is_harmonic_and_keeps_known_pixels():
    # a linear ramp is harmonic: filling a hole in it must give the ramp back (nearly), and
    # known pixels are returned exactly
    h, w = 32, 48
    ramp = torch.linspace(0, 1, w).expand(h, w)[None, None].clone()
    known = torch.ones(1, 1, h, w)
    known[..., 8:24, 10:30] = 0
    filled = smooth_fill(ramp * known, known, iterations=200)
    assert torch.equal(filled[known > 0], ramp[known > 0])
    assert float((filled - ramp).abs().max()) < 0.02


def test_group_norm_generator_is_the_same_in_train_and_eval():
    # the first models' BatchNorm with batch 4 behaved very differently in eval mode; with
    # GroupNorm a sample's output does not depend on the mode or on the rest of its batch
    g = Generator(GeneratorConfig(ngf=8, n_blocks=1))
    with torch.no_grad():
        g.head.weight.normal_(0, 0.1)  # a non-trivial residual
    x, mask = torch.randn(3, 5, 32, 64), (torch.rand(3, 1, 32, 64) > 0.4).float()
    with torch.no_grad():
        train_out = g.train().predict(x, mask)
        eval_out = g.eval().predict(x, mask)
        alone = g.predict(x[:1], mask[:1])
    torch.testing.assert_close(train_out, eval_out)
    torch.testing.assert_close(alone, eval_out[:1], atol=1e-5, rtol=1e-5)


def test_first_architecture_checkpoints_still_load(tmp_path):
    legacy = GeneratorConfig(ngf=8, n_blocks=1, predict_rotation=True, norm="batch",
                             skips=False, fill="none")
    g = Generator(legacy)
    flat = {}  # the first architecture stored its upsampling as one flat Sequential: up.0..8
    for k, v in g.state_dict().items():
        if k.startswith("up."):
            _, blk, j, rest = k.split(".", 3)
            k = f"up.{3 * int(blk) + int(j)}.{rest}"
        flat[k] = v
    cfg = {k: v for k, v in asdict(legacy).items() if k not in ("norm", "skips", "fill")}
    path = tmp_path / "old.pt"
    torch.save({"kind": "pirqa-generator", "config": cfg, "state_dict": flat}, path)
    loaded = load_generator(path)
    assert loaded.config == legacy
    for k, v in g.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


# --- inference ----------------------------------------------------------------------------


def test_inpaint_never_changes_a_known_pixel():
    g = warm_batchnorm(Generator(GeneratorConfig.named("tiny")))
    ch, mask = synthetic_image(32, 90)
    for tile in (None, 48):
        out = inpaint(g, ch, mask, tile=tile)
        assert out.shape == ch.shape and out.dtype == np.float32
        assert np.array_equal(out[:, mask], ch[:, mask])  # bit for bit, depth included
        assert np.all(np.isfinite(out)) and np.all(out[3] >= 0)
        assert np.all((out[:3] >= 0) & (out[:3] <= 1))


@given(width=st.integers(1, 3000), tile=st.sampled_from([64, 128, 256, 512]),
       overlap_frac=st.sampled_from([0.25, 0.5]))
@settings(max_examples=200, deadline=None)
def test_tile_spans_cover_the_width_on_the_stride_grid(width, tile, overlap_frac):
    m = 8
    overlap = int(tile * overlap_frac) // m * m
    spans = tile_spans(width, tile, overlap, m)
    assert spans[0][0] == 0 and spans[-1][1] == width
    total = np.zeros(width)
    for (lo, hi), nxt in zip(spans, [*spans[1:], None], strict=True):
        assert lo % m == 0 and hi - lo <= tile + m
        if nxt is not None:
            assert hi - nxt[0] >= overlap  # neighbours share at least `overlap` columns
        total[lo:hi] += _blend_weights((lo, hi), width, overlap)
    assert np.all(total > 0)


def test_tiled_equals_whole_for_a_local_network():
    # with no global branch the receptive field (~50 px) fits in the discarded quarter of each
    # overlap, so tiled inference must reproduce the whole-image result
    g = warm_batchnorm(Generator(LOCAL))
    ch, mask = synthetic_image(32, 700)
    whole = inpaint(g, ch, mask)
    tiled = inpaint(g, ch, mask, tile=384, overlap=256)
    assert len(tile_spans(700, 384, 256, 8)) >= 3
    np.testing.assert_allclose(tiled, whole, atol=1e-5)


def test_tiled_ffc_blends_its_tiles():
    # with the global branch each tile sees only itself; the blend must equal each tile's own
    # output where that tile alone has weight, and the whole-image result when one tile spans
    g = warm_batchnorm(Generator(GeneratorConfig.named("tiny")))
    ch, mask = synthetic_image(32, 600)
    np.testing.assert_array_equal(inpaint(g, ch, mask, tile=1024), inpaint(g, ch, mask))
    tiled = inpaint(g, ch, mask, tile=256, overlap=64)
    spans = tile_spans(600, 256, 64, 8)
    lo, hi = spans[1]
    x, stats = normalise_channels(ch, mask)  # the image's stats, as inpaint uses them
    with torch.no_grad():
        alone = g(torch.from_numpy(x[:, :, lo:hi])[None],
                  torch.from_numpy(mask[:, lo:hi])[None, None])[0].numpy()
    alone = denormalise_channels(alone, stats)
    inner = slice(spans[0][1] - lo, spans[2][0] - lo)  # columns covered by tile 1 only
    assert inner.stop > inner.start
    np.testing.assert_allclose(tiled[:, :, lo:hi][:, :, inner], alone[:, :, inner], atol=1e-5)


def test_tiled_inference_bounds_the_processed_width():
    g = Generator(GeneratorConfig(ngf=4, n_blocks=1)).eval()
    widths: list[int] = []
    g.register_forward_pre_hook(lambda mod, args: widths.append(args[0].shape[-1]))
    ch, mask = synthetic_image(16, 9353)
    out = inpaint(g, ch, mask, tile=1024)
    assert np.array_equal(out[:, mask], ch[:, mask])
    assert len(widths) >= 9 and max(widths) <= 1024 + g.multiple


# --- checkpoints --------------------------------------------------------------------------


def test_generator_checkpoint_round_trip(tmp_path):
    g = warm_batchnorm(Generator(GeneratorConfig(ngf=8, n_blocks=2)))
    blob = save_generator(g)
    path = tmp_path / "g.pt"
    path.write_bytes(blob)
    ch, mask = synthetic_image(16, 40)
    ref = inpaint(g, ch, mask)
    for source in (blob, path, str(path)):
        g2 = load_generator(source)
        assert g2.config == g.config
        np.testing.assert_array_equal(inpaint(g2, ch, mask), ref)
    with pytest.raises(PirqaInputError):
        load_generator(b"not a checkpoint")


# --- discriminators and frozen feature networks -------------------------------------------


def test_projected_discriminator_freezes_the_pretrained_features():
    d = ProjectedDiscriminator(DiscriminatorConfig(ndf=16, proj_channels=(8, 16, 32, 64)))
    d.train()
    assert not d.backbone.training  # ImageNet BN statistics stay
    assert all(not p.requires_grad for p in d.backbone.parameters())
    assert all(not p.requires_grad for p in (*d.ccm.parameters(), *d.csm.parameters()))
    trainable = {n.split(".")[0] for n, p in d.named_parameters() if p.requires_grad}
    assert trainable == {"adapter", "heads"}
    ref = _efficientnet_lite0_state()["_conv_stem.weight"]
    assert torch.equal(d.backbone.stem[0].weight, ref)  # the shipped ImageNet weights
    x = torch.rand(3, 5, 64, 64, requires_grad=True)
    logits = d(x)
    assert logits.shape[0] == 3 and logits.ndim == 2
    logits.mean().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0  # the generator gets a gradient
    feats = EfficientNetLite0Features()(torch.rand(1, 3, 96, 96) * 2 - 1)
    assert [f.shape[1] for f in feats] == [24, 40, 112, 320]
    assert [f.shape[-1] for f in feats] == [24, 12, 6, 3]


def test_patch_discriminator_outputs_patch_logits():
    d = PatchDiscriminator(DiscriminatorConfig(kind="patch", ndf=16, n_layers=3))
    logits = d(torch.rand(2, 5, 64, 64))
    assert logits.shape == (2, 64)  # an 8 x 8 grid of patch logits


def test_vgg19_features_load_the_shipped_weights():
    vgg = VGG19Features(depth=3)
    state = _vgg_normalised_state()
    assert torch.equal(vgg.layers[2].weight, state["2.weight"])
    assert torch.equal(vgg.layers[16].weight, state["16.weight"])
    feats = vgg(torch.rand(2, 3, 32, 32))
    assert [tuple(f.shape[1:]) for f in feats] == [(64, 32, 32), (128, 16, 16), (256, 8, 8)]
    assert all(not p.requires_grad for p in vgg.parameters())


def test_generator_runs_under_bfloat16_autocast():
    # the GPU path trains under bf16 autocast; the FFT must stay in float32 (checked on CPU)
    g = Generator(GeneratorConfig.named("tiny")).train()
    x = torch.randn(2, 5, 16, 40)
    mask = torch.rand(2, 1, 16, 40) > 0.5
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pred = g.predict(x, mask)
        unit = g.blocks[0].conv1.g2g.fourier
        fu = unit(torch.randn(1, unit.conv.in_channels // 2, 8, 10, dtype=torch.bfloat16))
    assert fu.dtype == torch.bfloat16 and torch.isfinite(pred).all()
    pred.float().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in g.parameters() if p.grad is not None)


def test_an_exemplar_config_without_colour_residual_keeps_the_fills_colour():
    # tiny-course restores geometry only: whatever its weights, the colour it returns is the
    # course-quilting fill's, and its depth is the fill's plus the learned residual
    g = Generator(GeneratorConfig.named("tiny-course")).eval()
    assert g.config.fill == "course" and not g.config.colour_residual
    with torch.no_grad():
        torch.nn.init.normal_(g.head.weight, std=0.05)
    ch, mask = synthetic_image(32, 96)
    x, _ = normalise_channels(ch, mask)
    xt, mt = torch.from_numpy(x)[None], torch.from_numpy(mask)[None, None].float()
    fill = classical_fill(xt, mt, "course")
    with torch.no_grad():
        pred = g.predict(xt, mt, fill)
    torch.testing.assert_close(pred[:, :3], fill[:, :3].clamp(0, 1))
    assert float((pred[:, 3] - fill[:, 3]).abs().mean()) > 1e-3  # the depth residual acts
    with pytest.raises(PirqaInputError, match="colour_residual"):
        GeneratorConfig(fill="none", colour_residual=False)
