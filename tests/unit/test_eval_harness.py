"""The evaluation protocol: incomplete set, baselines, the harness's tables and ``pirqa eval``.

The quick run: two small synthetic walls projected at 64 rows (6 cm pixels), 32-pixel
stamps, 2 training steps per learned method, 2 FID windows.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pirqa.cli import main
from pirqa.errors import PirqaInputError
from pirqa.evaluation import baselines as bl
from pirqa.evaluation.harness import evaluation_windows, parse_methods, run_eval, train_config
from pirqa.evaluation.masks import make_incomplete_set, mask_windows
from pirqa.evaluation.metrics import chamfer
from pirqa.mcop import parse_footprint, project_cloud
from pirqa.mcop.reproject import reproject_arrays
from pirqa.model import Generator, GeneratorConfig, save_generator
from pirqa.synth import make_structure

FAST = {"batch_size": 2, "crop_width": 64, "sim_layers": 2, "disc_ndf": 16}


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _synthetic(kind: str, seed: int):
    # 64 rows of 6 cm for speed: they hold 2.16 m, so the walls are 1.8 m high
    sample = make_structure(kind, seed, n_points=30_000, height_m=1.8)
    return project_cloud(sample.input, parse_footprint(sample.footprint), pixel_size=0.06,
                         height_px=64)


@pytest.fixture(scope="module")
def walls():
    return [(f"wall{s}", _synthetic("wall", s)) for s in (0, 1)]


# ------------------------------------------------------------------------------- masks


def test_mask_windows_match_a_brute_force_count():
    rng = np.random.default_rng(0)
    masks = [rng.random((20, 30)) < p for p in (0.3, 0.6)]
    idx, ys, xs = mask_windows(masks, window=8, completeness=(0.2, 0.8), stride=1)
    expected = {(k, y, x) for k, m in enumerate(masks) for y in range(13) for x in range(23)
                if 0.2 <= m[y:y + 8, x:x + 8].mean() <= 0.8}
    assert set(zip(idx.tolist(), ys.tolist(), xs.tolist(), strict=True)) == expected
    assert len(expected) > 0


def test_incomplete_set_stamps_real_mask_shapes_reproducibly(walls):
    inc = make_incomplete_set(walls, window=32, seed=3, stamps_per_image=3)
    again = make_incomplete_set(walls, window=32, seed=3, stamps_per_image=3)
    other = make_incomplete_set(walls, window=32, seed=4, stamps_per_image=3)
    assert all(np.array_equal(a.removed, b.removed) for a, b in zip(inc.items, again.items,
                                                                     strict=True))
    assert any(not np.array_equal(a.removed, b.removed) for a, b in zip(inc.items, other.items,
                                                                         strict=True))
    for k, item in enumerate(inc.items):
        original, incomplete = item.original, item.incomplete
        assert item.removed.any() and not (item.removed & ~original.mask).any()
        np.testing.assert_array_equal(incomplete.mask, original.mask & ~item.removed)
        assert np.isinf(incomplete.depth[item.removed]).all()  # erased, not just masked
        assert (incomplete.rgb[:, item.removed] == 0).all()
        kept = incomplete.mask
        np.testing.assert_array_equal(incomplete.channels[:, kept], original.channels[:, kept])
        assert 1 <= len(item.stamps) <= 3
        union = np.zeros_like(item.removed)
        for s in item.stamps:
            assert 0.2 <= s.completeness <= 0.8
            assert s.source != k  # another image's mask
            source = walls[s.source][1].mask[s.sy:s.sy + 32, s.sx:s.sx + 32]
            assert source.mean() == pytest.approx(s.completeness)
            lost = original.mask[s.y:s.y + 32, s.x:s.x + 32] & ~source
            assert s.removed == int(lost.sum())
            union[s.y:s.y + 32, s.x:s.x + 32] |= lost
        np.testing.assert_array_equal(union, item.removed)  # nothing else was removed
    assert inc.summary()["removed_pixels"] == inc.n_removed > 0


def test_incomplete_set_rejects_a_window_that_does_not_fit(walls):
    with pytest.raises(PirqaInputError, match="does not fit"):
        make_incomplete_set(walls, window=128)


def test_evaluation_windows_cover_removed_pixels(walls):
    inc = make_incomplete_set(walls, window=32, seed=0)
    windows = evaluation_windows(inc, 10, size=32, seed=0)
    assert 1 <= len(windows) <= 10 and len(set(windows)) == len(windows)
    for k, y, x in windows:
        assert inc.items[k].removed[y:y + 32, x:x + 32].any()
    assert windows == evaluation_windows(inc, 10, size=32, seed=0)


# ------------------------------------------------------------------------------- baselines


@pytest.mark.parametrize("method", ["telea", "ns"])
def test_opencv_fills_only_unknown_pixels_and_follows_a_ramp(method):
    h, w = 40, 60
    yy, xx = np.mgrid[0:h, 0:w]
    ch = np.zeros((5, h, w), np.float32)
    ch[0] = xx / w
    ch[1] = yy / h
    ch[2] = 0.5
    ch[3] = 3.0 + 0.01 * xx  # metres
    ch[4, 20] = np.pi
    mask = np.ones((h, w), bool)
    mask[15:25, 25:35] = False
    ch[:3, ~mask], ch[3, ~mask] = 0.0, np.inf
    out = bl.opencv_inpaint(ch, mask, method=method)
    np.testing.assert_array_equal(out[:, mask], ch[:, mask])  # known pixels bit for bit
    np.testing.assert_array_equal(out[4], ch[4])  # the guide
    hole = ~mask
    assert np.isfinite(out[:, hole]).all()
    err_rgb = np.abs(out[0, hole] - (xx / w)[hole])
    err_depth = np.abs(out[3, hole] - (3.0 + 0.01 * xx)[hole])  # metres, on a 0.6 m ramp
    assert err_rgb.mean() < 0.02 and err_rgb.max() < 0.08
    assert err_depth.mean() < 0.012 and err_depth.max() < 0.05


def test_the_rebuilt_camera_puts_reprojected_points_back_in_their_pixels(walls):
    image = walls[0][1]
    xyz, rows, cols = reproject_arrays(image)
    channels, hit = bl.project_into(image, xyz, image.channels[:3][:, rows, cols].T)
    assert (hit == image.mask).mean() > 0.99
    both = hit & image.mask
    assert np.median(np.abs(channels[3][both] - image.depth[both])) < 1e-4


def test_poisson_baseline_keeps_known_pixels_and_covers_holes(walls):
    item = make_incomplete_set(walls, window=32, seed=0).items[0]
    channels, hit = bl.PoissonBaseline()(item.incomplete)
    known = item.incomplete.mask
    np.testing.assert_array_equal(channels[:, known], item.incomplete.channels[:, known])
    assert not (hit & known).any()
    covered = hit & item.removed
    assert covered.mean() > 0 and covered.sum() > 0.3 * item.removed.sum()
    err = np.abs(channels[3][covered] - item.original.depth[covered])
    assert np.median(err) < 0.1  # within 10 cm of the removed surface


def test_methods_are_parsed_and_checked():
    assert parse_methods("all") == list(bl.METHODS)
    assert parse_methods("ours, telea,ours") == ["ours", "telea"]
    with pytest.raises(PirqaInputError, match="unknown method"):
        parse_methods("ours,acl")
    assert train_config("ssii").observation == "mask"
    assert not train_config("ssii").use_sim
    assert train_config("no_sim") == replace(train_config("ours"), use_sim=False)


# ------------------------------------------------------------------------------- the harness


@pytest.fixture(scope="module")
def quick_run(walls, tmp_path_factory):
    torch.set_num_threads(1)  # module fixtures run before the autouse one
    out = tmp_path_factory.mktemp("eval")
    model = out / "given.pt"
    torch.manual_seed(0)
    model.write_bytes(save_generator(Generator(GeneratorConfig.named("tiny"))))
    report = run_eval(walls, "all", out_dir=out / "run", seed=0, steps=2, n_windows=2,
                      train_overrides=FAST, model=model, command="quick run",
                      log=lambda message: None)
    return out / "run", report


def test_harness_writes_both_tables_with_every_method(quick_run):
    out, report = quick_run
    assert json.loads((out / "results.json").read_text()) == report
    rows = {m["key"]: m for m in report["methods"]}
    assert list(rows) == list(bl.ROW_ORDER)  # every row, in the paper's order
    for key in ("acl_spc", "p2c"):
        assert rows[key]["status"] == "not run" and rows[key]["reason"]
    for key in (*bl.METHODS, "given"):
        r = rows[key]
        assert r["status"] == "ok", (key, r["reason"])
        for part in ("texture", "geometry"):
            for metric in ("mae", "ssim", "psnr", "fid"):
                assert r[part][metric] is not None and np.isfinite(r[part][metric]), (key, part)
            assert 0.0 <= r[part]["mae"] <= 1.0 and -1.0 <= r[part]["ssim"] <= 1.0
        assert r["chamfer_cm"]["CD"] == pytest.approx(r["chamfer_cm"]["P"]
                                                      + r["chamfer_cm"]["C"])
        assert r["chamfer_cm"]["CD"] > 0
    for key in bl.LEARNED:
        assert rows[key]["steps"] == 2 and rows[key]["coverage"] == 1.0
    assert 0.0 < rows["point"]["coverage"] <= 1.0
    p = report["protocol"]
    assert (p["seed"], p["steps"], p["images"], p["eval_windows"], p["window"]) == (0, 2, 2, 2,
                                                                                   32)
    assert report["command"] == "quick run" and report["machine"]["cpu_count"] >= 1
    md = (out / "results.md").read_text()
    table1, table2 = md.split("## Table 1")[1].split("## Table 2")
    for r in report["methods"]:
        assert table1.count(f"| {r['label']} |") == 4  # MAE, SSIM, PSNR, FID
        assert r["label"] in table2
    assert "ACL-SPC — not run (not reimplemented" in table2
    assert "quick run" in md and "2 training steps" in md
    assert (out / "models" / "ours" / "generator.pt").is_file()


def test_every_method_is_scored_on_the_same_removed_pixels(quick_run, walls):
    out, report = quick_run
    rows = {m["key"]: m for m in report["methods"]}
    inc = make_incomplete_set(walls, window=32, seed=0)  # the harness's set, rebuilt
    abs_err, n, cd, counts = 0.0, 0, [], []
    for item in inc.items:
        filled = bl.opencv_inpaint(item.incomplete.channels, item.incomplete.mask,
                                   method="telea")
        abs_err += float(np.abs(filled[:3, item.removed]
                                - item.original.rgb[:, item.removed]).sum()) / 3
        n += int(item.removed.sum())
        pred = reproject_arrays(item.original.with_channels(filled), item.removed)[0]
        truth = reproject_arrays(item.original, item.removed)[0]
        cd.append(100 * chamfer(pred, truth)["CD"])  # centimetres
        counts.append(len(truth))
    # float32 errors summed in another order: equal to ~1e-8
    assert rows["telea"]["texture"]["mae"] == pytest.approx(abs_err / n, rel=1e-7)
    assert rows["telea"]["chamfer_cm"]["CD"] == pytest.approx(np.average(cd, weights=counts))
    assert report["protocol"]["removed_pixels"] == n


def test_cli_eval_projects_synthetic_samples(tmp_path, capsys):
    data = tmp_path / "data"
    for seed in (0, 1):
        assert main(["synth", "--kind", "wall", "--seed", str(seed), "--points", "30000",
                     "--out-dir", str(data / f"wall{seed}")]) == 0
    out = tmp_path / "out"
    code = main(["eval", "--data", str(data), "--out-dir", str(out), "--methods", "telea,ns",
                 "--windows", "0", "--height-px", "64"])  # pixels sized to hold each wall
    assert code == 0
    report = json.loads((out / "results.json").read_text())
    rows = {m["key"]: m for m in report["methods"]}
    assert rows["telea"]["status"] == rows["ns"]["status"] == "ok"
    assert rows["ours"]["status"] == "not run"
    assert rows["ours"]["reason"] == "not selected with --methods"
    assert rows["given"]["status"] == "not run" and "--model" in rows["given"]["reason"]
    assert report["protocol"]["image_ids"] == ["wall0", "wall1"]
    assert report["command"].startswith("pirqa eval --data ")
    assert "--methods telea,ns" in report["command"]
    assert rows["telea"]["texture"]["fid"] is None  # --windows 0: no FID
    assert "not run" in (out / "results.md").read_text()


def test_cli_eval_exits_2_on_a_bad_data_folder(tmp_path, capsys):
    out = str(tmp_path / "out")
    assert main(["eval", "--data", str(tmp_path / "missing"), "--out-dir", out]) == 2
    assert "is not a folder" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["eval", "--data", str(empty), "--out-dir", out]) == 2
    assert "no MCOP .npz file" in capsys.readouterr().err
    (empty / "broken.npz").write_bytes(b"not a zip")
    assert main(["eval", "--data", str(empty), "--out-dir", out]) == 2
    assert "broken.npz" in capsys.readouterr().err
    assert main(["eval", "--data", str(empty), "--out-dir", out, "--methods", "magic"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_learned_methods_need_one_image_height(walls, tmp_path):
    sample = make_structure("wall", 2, n_points=30_000)
    taller = project_cloud(sample.input, parse_footprint(sample.footprint), pixel_size=0.06,
                           height_px=96)
    with pytest.raises(PirqaInputError, match="several heights"):
        run_eval([*walls, ("tall", taller)], "ours", out_dir=tmp_path, log=lambda m: None)
    assert not (tmp_path / "results.json").exists()
