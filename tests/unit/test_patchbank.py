"""The patch bank against a brute-force reference; uniform sampling; incremental rebuilds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

import pirqa.patchbank as pb
from pirqa.errors import PirqaInputError
from pirqa.model import normalise_channels
from pirqa.patchbank import PatchBank, known_windows, large_window_bank, window_for_height


def brute_force(mask: np.ndarray, window: int, min_known: float) -> set[tuple[int, int]]:
    h, w = mask.shape
    return {(y, x) for y in range(h - window + 1) for x in range(w - window + 1)
            if mask[y:y + window, x:x + window].mean() >= min_known}


def image(h: int, w: int, seed: int, p_known: float = 0.9):
    rng = np.random.default_rng(seed)
    mask = rng.random((h, w)) < p_known
    ch = rng.random((5, h, w)).astype(np.float32)
    ch[3] = 1.0 + ch[3]
    ch[3][~mask] = np.inf
    return ch, mask


@given(seed=st.integers(0, 10_000), window=st.integers(2, 7),
       p=st.sampled_from([0.8, 0.95, 0.99]), min_known=st.sampled_from([0.5, 0.95, 1.0]))
@settings(max_examples=60, deadline=None)
def test_known_windows_match_brute_force(seed, window, p, min_known):
    rng = np.random.default_rng(seed)
    mask = rng.random((13, 17)) < p
    ys, xs = known_windows(mask, window, min_known)
    assert set(zip(ys.tolist(), xs.tolist(), strict=True)) == brute_force(mask, window, min_known)
    assert len(ys) == len(set(zip(ys.tolist(), xs.tolist(), strict=True)))


def test_threshold_is_inclusive_at_exactly_95_percent():
    mask = np.ones((20, 20), bool)
    mask[0, :1] = False  # window 20x20: 399/400 known
    assert len(known_windows(mask, 20, 0.9975)[0]) == 1  # exactly 399/400: included
    assert len(known_windows(mask, 20, 0.998)[0]) == 0
    mask[0, :20] = False  # 380/400 = 95 % exactly
    assert len(known_windows(mask, 20, 0.95)[0]) == 1
    mask[1, 0] = False  # 379/400 < 95 %
    assert len(known_windows(mask, 20, 0.95)[0]) == 0


def test_stride_picks_the_grid_subset():
    _, mask = image(40, 60, 1, 0.97)
    ys, xs = known_windows(mask, 8, 0.95)
    ys4, xs4 = known_windows(mask, 8, 0.95, stride=4)
    full = set(zip(ys.tolist(), xs.tolist(), strict=True))
    grid = {(y, x) for y, x in full if y % 4 == 0 and x % 4 == 0}
    assert set(zip(ys4.tolist(), xs4.tolist(), strict=True)) == grid


def test_bank_holds_only_windows_at_95_percent():
    images = [(f"img{i}", *image(32, 80 + 10 * i, i, 0.96)) for i in range(3)]
    bank = PatchBank.build(images, window=8)
    assert len(bank) > 0 and bank.n_images == 3
    masks = {i: m for i, (_, _, m) in enumerate(images)}
    for k, y, x in zip(bank.image_index, bank.ys, bank.xs, strict=True):
        assert masks[k][y:y + 8, x:x + 8].mean() >= 0.95
    for k, (image_id, _, m) in enumerate(images):
        ys, xs = bank.windows_of(image_id)
        assert set(zip(ys.tolist(), xs.tolist(), strict=True)) == brute_force(m, 8, 0.95)
        assert bank.image_shapes[k].tolist() == list(m.shape)


def test_bank_statistics_match_the_images():
    images = [(f"img{i}", *image(16, 40, i)) for i in range(2)]
    bank = PatchBank.build(images, window=4)
    for k, (_, ch, m) in enumerate(images):
        _, dstats = normalise_channels(ch, m)
        assert bank.depth_mean[k] == pytest.approx(dstats.mean, rel=1e-5)
        assert bank.depth_std[k] == pytest.approx(dstats.std, rel=1e-5)
        assert bank.known_fraction[k] == pytest.approx(m.mean())
    mean, std = bank.channel_stats()
    allknown = np.concatenate([ch[:, m] for _, ch, m in images], axis=1).astype(np.float64)
    np.testing.assert_allclose(mean, allknown.mean(axis=1), rtol=1e-6)
    np.testing.assert_allclose(std, allknown.std(axis=1), rtol=1e-5)


def test_sampling_is_uniform_over_windows():
    # two images with very different numbers of windows: sampling is uniform over windows,
    # so the big image is drawn in proportion to its windows, not half of the time
    images = [("small", *image(10, 12, 0, 1.0)), ("big", *image(10, 40, 1, 1.0))]
    bank = PatchBank.build(images, window=6)
    n_small = len(bank.windows_of("small")[0])
    assert (n_small, len(bank)) == (5 * 7, 5 * 7 + 5 * 35)
    idx, ys, xs = bank.sample(60_000, np.random.default_rng(0))
    key = idx.astype(np.int64) * 10_000 + ys * 100 + xs
    all_keys = bank.image_index.astype(np.int64) * 10_000 + bank.ys * 100 + bank.xs
    counts = np.array([(key == k).sum() for k in all_keys])
    assert counts.sum() == 60_000 and counts.min() > 0
    assert stats.chisquare(counts).pvalue > 1e-3
    assert np.mean(idx == 0) == pytest.approx(n_small / len(bank), abs=0.01)


def test_sampling_shards_are_disjoint_and_cover_the_bank():
    bank = PatchBank.build([("a", *image(12, 30, 3, 1.0))], window=4)
    seen = []
    for rank in range(3):
        idx, ys, xs = bank.sample(5_000, np.random.default_rng(rank), rank=rank, world_size=3)
        seen.append(set(zip(ys.tolist(), xs.tolist(), strict=True)))
    assert not (seen[0] & seen[1]) and not (seen[1] & seen[2]) and not (seen[0] & seen[2])
    assert sum(len(s) for s in seen) == len(bank)


def test_add_images_scans_only_new_images(monkeypatch):
    first = [(f"img{i}", *image(16, 30, i)) for i in range(2)]
    bank = PatchBank.build(first, window=4)
    scanned = []
    real = pb.known_windows

    def counting(mask, *args, **kwargs):
        scanned.append(mask.shape)
        return real(mask, *args, **kwargs)

    monkeypatch.setattr(pb, "known_windows", counting)
    n_before = len(bank)
    added = bank.add_images([*first, ("img9", *image(16, 50, 9))])
    assert scanned == [(16, 50)]  # the two known images were skipped
    assert added == len(bank) - n_before > 0
    assert bank.image_ids == ["img0", "img1", "img9"]
    fresh = PatchBank.build([*first, ("img9", *image(16, 50, 9))], window=4)
    np.testing.assert_array_equal(bank.image_index, fresh.image_index)
    np.testing.assert_array_equal(bank.xs, fresh.xs)


def test_bytes_round_trip():
    bank = PatchBank.build([(f"s{i}", *image(16, 300 + i, i, 0.97)) for i in range(3)], window=6)
    blob = bank.to_bytes()
    back = PatchBank.from_bytes(blob)
    assert back.image_ids == bank.image_ids and back.window == 6
    for name in ("image_index", "ys", "xs", "depth_mean", "channel_sum", "image_shapes"):
        np.testing.assert_array_equal(getattr(back, name), getattr(bank, name))
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(back.sample(10, np.random.default_rng(5))[2],
                                  bank.sample(10, rng)[2])
    assert len(blob) < 8 * len(bank)  # compact: fewer than 8 bytes a window
    with pytest.raises(PirqaInputError):
        PatchBank.from_bytes(b"garbage")


def test_empty_bank_refuses_to_sample_and_windows_for_heights():
    _, mask = image(16, 20, 0, 0.5)
    bank = PatchBank.build([("x", np.zeros((5, 16, 20), np.float32), mask)], window=8)
    with pytest.raises(PirqaInputError):
        bank.sample(1, np.random.default_rng(0))
    assert (window_for_height(256), window_for_height(384)) == (64, 96)


def test_large_window_bank_picks_non_overlapping_evaluation_windows():
    ch, mask = image(64, 400, 2, 1.0)
    mask[:, 150:170] = False  # a gap no complete window may cross
    bank = large_window_bank([("e", ch, mask)], window=32, stride=4)
    assert bank.window == 32 and len(bank) > 0
    assert not np.any((bank.xs < 170) & (bank.xs + 32 > 150))
    idx, ys, xs = bank.sample_non_overlapping(6, np.random.default_rng(0))
    assert len(xs) == 6
    for a in range(6):
        for b in range(a + 1, 6):
            assert abs(int(xs[a]) - int(xs[b])) >= 32 or abs(int(ys[a]) - int(ys[b])) >= 32
