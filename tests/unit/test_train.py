"""The training loop: finite losses, learning, determinism, resumption, methods, DDP."""

from __future__ import annotations

import os
import socket
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from prometheus_client import REGISTRY
from wall_arrays import wall_image

from pirqa.errors import PirqaInputError
from pirqa.evaluation.heldout import classical_methods, make_cases, model_method, score_methods
from pirqa.model import Generator, GeneratorConfig, inpaint, load_generator
from pirqa.train import (
    GENERATOR,
    LAST,
    METHODS,
    TrainConfig,
    evaluate,
    hole_masks,
    read_checkpoint,
    train,
)

FAST = TrainConfig(window=16, crop_width=64, batch_size=2, max_steps=3, log_every=1,
                   checkpoint_every=2, sim_layers=2, disc_ndf=16, eval_windows=3)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def walls():
    return [(f"wall{i}", *wall_image(32, 140 + 20 * i, seed=i)) for i in range(3)]


def test_training_is_deterministic_with_a_seed(walls):
    config = replace(FAST, max_steps=2)
    a = train(config, walls).history
    b = train(config, walls).history
    c = train(replace(config, seed=1), walls).history
    assert len(a) == 2 and a == b  # same seed: the same losses, bit for bit, on the CPU
    assert a != c
    for record in a:
        assert all(np.isfinite(v) for v in record.values())


def test_a_killed_run_resumes_at_its_step(walls, tmp_path):
    config = replace(FAST, max_steps=4)
    whole = train(config, walls, out_dir=tmp_path / "whole").history
    # "kill" after two steps (checkpoint_every=2), then start again with the same command
    first = train(replace(config, max_steps=2), walls, out_dir=tmp_path / "killed")
    assert first.step == 2 and (tmp_path / "killed" / LAST).exists()
    again = train(config, walls, out_dir=tmp_path / "killed")
    assert again.resumed_from == 2 and again.step == 4
    assert [r["step"] for r in again.history] == [3, 4]  # continues from 2, not from 0
    assert again.history == whole[2:]  # and draws exactly what the uninterrupted run drew
    fresh = train(config, walls, out_dir=tmp_path / "killed", resume=False)
    assert fresh.resumed_from is None and fresh.history == whole


def test_checkpoints_carry_config_and_manifest(walls, tmp_path):
    train(FAST, walls, out_dir=tmp_path)
    ckpt = read_checkpoint((tmp_path / LAST).read_bytes())
    assert ckpt["step"] == 3
    assert TrainConfig.from_dict(ckpt["config"]) == FAST
    assert [m["id"] for m in ckpt["manifest"]] == ["wall0", "wall1", "wall2"]
    assert all(len(m["sha1"]) == 40 for m in ckpt["manifest"])
    assert not any(k.startswith("backbone.") for k in ckpt["discriminator"]["state_dict"])
    g_full, g_small = load_generator(tmp_path / LAST), load_generator(tmp_path / GENERATOR)
    ch, mask = walls[0][1], walls[0][2]
    np.testing.assert_array_equal(inpaint(g_full, ch, mask), inpaint(g_small, ch, mask))
    assert (tmp_path / GENERATOR).stat().st_size < 4_000_000


def test_a_short_run_lowers_the_held_out_error(walls):
    # 40 steps of the reconstruction recipe on three walls; scored on two walls it never saw,
    # on the same stamp-shaped hidden pixels, against its own untrained start (which is
    # Telea on depth) and OpenCV Telea: the trained generator must be better than both, with
    # the bootstrap interval of the paired difference below zero
    config = replace(FAST, max_steps=40, lr=1e-3, adv_start=10**9, holes=0.3,
                     betas=(0.9, 0.999))
    result = train(config, walls)
    held = [(f"held{i}", *wall_image(32, 160, seed=50 + i)) for i in range(2)]
    cases = make_cases(held, n=12, width=64, seed=0)
    scores = score_methods(cases, {
        "trained": model_method(result.generator),
        "untrained": model_method(Generator(GeneratorConfig.named("tiny"))),
        **classical_methods(("telea", "mean"))})
    for other in ("untrained", "telea", "mean"):
        diff = scores.paired("trained", other, "score")
        assert diff["hi"] < 0, (other, diff)
    assert scores.mean("trained", "depth_mae") < scores.mean("telea", "depth_mae")


@pytest.mark.parametrize("method", ["uair", "ssii_patch", "uair_cpu", "ssii_patch_cpu"])
def test_baselines_are_configurations_of_the_same_trainer(walls, method):
    config = TrainConfig.for_method(method, **{k: getattr(FAST, k) for k in (
        "window", "crop_width", "batch_size", "log_every", "sim_layers", "disc_ndf")},
        max_steps=1, adv_start=0)
    assert config.observation == METHODS[method].observation
    result = train(config, walls)
    (record,) = result.history
    assert all(np.isfinite(v) for v in record.values())
    if method.startswith("ssii_patch"):
        assert config.discriminator == "patch" and not config.use_sim
        assert record["sim"] == 0.0
    else:
        assert config.observation == "mask" and config.discriminator == "projected"


def test_metrics_are_exported(walls):
    before = REGISTRY.get_sample_value("pirqa_train_iterations_total") or 0.0
    result = train(replace(FAST, max_steps=2), walls)
    assert REGISTRY.get_sample_value("pirqa_train_iterations_total") == before + 2
    assert REGISTRY.get_sample_value("pirqa_train_loss", {"term": "cons"}) == \
        result.history[-1]["cons"]
    assert REGISTRY.get_sample_value("pirqa_train_iterations_per_second") > 0
    assert REGISTRY.get_sample_value("pirqa_train_learning_rate") == pytest.approx(3e-4)


def test_learning_rate_schedule(walls):
    logged = []
    train(replace(FAST, max_steps=3, lr_decay_every=1, lr_decay=0.5), walls, log=logged.append)
    assert [r["lr"] for r in logged if "lr" in r] == pytest.approx([1.5e-4, 7.5e-5, 3.75e-5])


def test_evaluate_scores_hidden_known_pixels(walls):
    torch.manual_seed(0)
    g = Generator(GeneratorConfig.named("tiny")).eval()
    scores = evaluate(g, walls, n_windows=3, window=16, seed=0)
    assert scores["n_windows"] >= 1
    for key in ("mae_rgb", "mae_depth", "score", "baseline_mae_rgb", "baseline_score"):
        assert np.isfinite(scores[key]) and scores[key] >= 0
    assert scores == evaluate(g, walls, n_windows=3, window=16, seed=0)  # repeatable


def test_hole_masks_cover_the_requested_fraction():
    holes = hole_masks(np.random.default_rng(0), 8, 32, 64, 0.25)
    frac = holes.mean(dim=(1, 2, 3))
    assert holes.shape == (8, 1, 32, 64) and torch.all(frac >= 0.25) and torch.all(frac < 0.7)
    assert hole_masks(np.random.default_rng(0), 2, 8, 8, 0.0).sum() == 0


def test_bad_training_inputs_raise_input_errors(walls):
    mixed = [walls[0], ("tall", *wall_image(48, 100))]
    with pytest.raises(PirqaInputError):
        train(FAST, mixed)
    with pytest.raises(PirqaInputError):
        TrainConfig.for_method("gan-of-the-week")
    with pytest.raises(PirqaInputError):
        TrainConfig(observation="full")
    with pytest.raises(PirqaInputError):  # a window that no image can supply
        train(replace(FAST, window=30, min_known=1.0), walls)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str, walls) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    # the from-scratch discriminator and no L_sim: no pretrained weights to load per process
    config = replace(FAST, max_steps=2, discriminator="patch", use_sim=False)
    result = train(config, walls, out_dir=os.path.join(out, "ckpt"))
    torch.save({"history": result.history, "generator": result.generator.state_dict()},
               os.path.join(out, f"rank{rank}.pt"))


def test_ddp_on_cpu_with_gloo(walls, tmp_path):
    port = _free_port()
    mp.spawn(_ddp_worker, args=(2, port, str(tmp_path), walls), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    assert len(r0["history"]) == len(r1["history"]) == 2
    assert r0["history"] != r1["history"]  # each rank drew its own crops and bank shard
    for name, value in r0["generator"].items():  # averaged gradients: the ranks agree
        torch.testing.assert_close(value, r1["generator"][name], msg=name)
    saved = load_generator(tmp_path / "ckpt" / GENERATOR).state_dict()
    for name, value in saved.items():
        torch.testing.assert_close(value, r0["generator"][name], msg=name)
    ckpt = read_checkpoint((tmp_path / "ckpt" / LAST).read_bytes())
    assert ckpt["world_size"] == 2 and ckpt["step"] == 2
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [GENERATOR, LAST]


def test_a_time_budget_is_kept_when_steps_are_slow(walls):
    """A step that would not fit in what is left of the budget is not started: the run ends
    inside its budget even when each step is slow (the adaptation's overrun of 23 % under
    load came from starting a step at the limit)."""
    import time

    slow = [(f"s{i}", *wall_image(64, 400, seed=40 + i)) for i in range(2)]
    config = replace(FAST, window=32, crop_width=256, batch_size=4, max_steps=10**6,
                     time_budget_s=10.0, checkpoint_every=10**6, log_every=10**6)
    train(replace(config, max_steps=1, time_budget_s=0.0), slow)  # first-use costs paid
    t0 = time.perf_counter()
    result = train(config, slow)
    took = time.perf_counter() - t0
    assert result.step >= 2  # steps of about 2 s each here
    assert took <= 10.0, f"{took:.1f} s for a 10 s budget ({result.step} steps)"


def test_adaptation_starts_from_the_best_of_its_starts():
    """A site's earlier adapted weights are an alternative start: the adaptation scores every
    start on the structure's held-out columns and begins from the best one."""
    from pirqa.train import adapt

    channels, mask = wall_image(64, 512, seed=7)
    plain = Generator(GeneratorConfig.named("tiny")).eval()  # untrained: the classical fill
    torch.manual_seed(3)
    broken = Generator(GeneratorConfig.named("tiny")).eval()
    with torch.no_grad():  # a head far from zero: a residual of noise on every pixel
        for p in broken.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    kept = adapt(plain, (channels, mask), budget_s=4.0, alternatives=[("site", broken)])
    assert kept.start == "given" and set(kept.start_scores) == {"given", "site"}
    assert kept.start_scores["given"] < kept.start_scores["site"]
    assert kept.generator is plain and not kept.adopted
    taken = adapt(broken, (channels, mask), budget_s=4.0, alternatives=[("site", plain)])
    assert taken.start == "site" and taken.generator is plain
    assert taken.score_before == pytest.approx(kept.start_scores["given"])
    assert taken.to_dict()["start"] == "site"


def test_stamps_hide_pixels_of_a_mostly_missing_image():
    """An eroded structure's own image under its guide is 70-80 % missing: whole stamps of
    it would hide most of a crop and were all passed over, so adaptation trained on nothing
    (every loss 0, the held-out score unchanged to the last digit). A piece of a stamp is
    used instead."""
    from pirqa.train import stamp_holes

    rng = np.random.default_rng(0)
    masks = [torch.from_numpy(rng.random((64, 400)) < 0.2) for _ in range(2)]  # 80 % missing
    holes = stamp_holes(np.random.default_rng(1), masks, 6, 128, 0.3)
    assert holes.shape == (6, 1, 64, 128)
    for i in range(6):
        assert holes[i].mean() > 0.05  # every sample hides something
    known = masks[0][:, :128].float()
    assert (known * holes[0, 0]).sum() > 0  # and some of what a crop shows
    # images whose stamps fit draw exactly as before (the fallback has its own generator)
    half = [torch.from_numpy(rng.random((64, 400)) < 0.8) for _ in range(2)]
    a = stamp_holes(np.random.default_rng(2), half, 4, 128, 0.3)
    b = stamp_holes(np.random.default_rng(2), half, 4, 128, 0.3)
    assert torch.equal(a, b) and all(a[i].any() for i in range(4))


def test_adaptation_keeps_its_best_held_out_snapshot():
    """Early stopping on the held-out columns: the fine-tune is scored every few steps and the
    best snapshot (if better than the start and no worse on geometry) is what is returned, not
    the last step; with a step count the budget cannot cut short, a rerun is the same run.
    Two starts: the untrained generator (the classical fill: 6 steps do not beat it, it is
    kept) and one with noise in its weights (6 steps repair some of it: adopted)."""
    import copy

    from pirqa.train import ADAPT_GEOMETRY_SLACK, adapt, adaptation_score, geometry_score

    channels, mask = wall_image(64, 512, seed=7)
    plain = Generator(GeneratorConfig.named("tiny")).eval()
    torch.manual_seed(3)
    noisy = Generator(GeneratorConfig.named("tiny")).eval()
    with torch.no_grad():
        for p in noisy.parameters():
            p.add_(torch.randn_like(p) * 0.02)
    adopted = []
    for start in (plain, noisy):
        seen: dict[int, dict] = {}

        def keep(step, held_out, g, seen=seen):
            seen[step] = copy.deepcopy(g.state_dict())

        res = adapt(start, (channels, mask), budget_s=600.0, max_steps=6, snapshot_every=2,
                    on_snapshot=keep)
        assert res.steps == 6 and [s for s, _ in res.curve] == [2, 4, 6]
        assert sorted(seen) == [2, 4, 6] and set(res.held_out) == {0, 2, 4, 6}
        assert res.score_before == pytest.approx(adaptation_score(res.held_out[0]))
        for step, value in res.curve:
            assert value == pytest.approx(adaptation_score(res.held_out[step]))
        limit = ADAPT_GEOMETRY_SLACK * geometry_score(res.held_out[0])
        admissible = [(v, s) for s, v in res.curve if geometry_score(res.held_out[s]) <= limit]
        best_value, best_step = min(admissible, default=(np.inf, 0))
        if best_value < res.score_before:
            assert res.adopted and res.best_step == best_step
            assert res.score_after == pytest.approx(best_value)
            for name, value in res.generator.state_dict().items():
                torch.testing.assert_close(value, seen[best_step][name], msg=name)
        else:
            assert not res.adopted and res.best_step == 0 and res.generator is start
        adopted.append(res.adopted)
        assert res.to_dict()["curve"] == [[s, v] for s, v in res.curve]
    assert adopted == [False, True]
    again = adapt(noisy, (channels, mask), budget_s=600.0, max_steps=6, snapshot_every=2)
    assert again.curve == res.curve and again.best_step == res.best_step
