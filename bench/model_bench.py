"""Completion-network benchmark: training speed, inference time and memory, a learning check.

- ``speed``: training iterations per second (batch 4, 256 x 256 crops, the paper's setting)
  and tiled inference time / peak memory for a 256 x 4096 and a 384 x 9353 image, for the
  ``tiny`` and ``base`` generators on this machine (CPU unless CUDA is there).
- ``learning``: train ``tiny`` on synthetic eroded walls, then score held-out walls with
  synthetic masks (masked-region MAE on pixels that were observed): the trained model must be
  clearly better than the untrained one and than filling with the mean.

Each measurement runs in its own child process, so its peak memory (ru_maxrss) is its own.
Usage: python bench/model_bench.py [--only speed|learning] [--steps 300] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "unit"))  # wall_arrays: synthetic walls


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _train_speed(config_name: str, steps: int, queue) -> None:
    import torch
    from wall_arrays import wall_image

    from pirqa.train import TrainConfig, train

    images = [(f"w{i}", *wall_image(256, 1024, seed=i)) for i in range(2)]
    config = TrainConfig(generator=config_name, crop_width=256, batch_size=4, max_steps=1,
                         log_every=1, checkpoint_every=10**9)
    train(config, images)  # warm-up: weights loading, first-call overheads
    t = time.perf_counter()
    train(replace(config, max_steps=steps), images)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    dt = time.perf_counter() - t
    queue.put({"config": config_name, "steps": steps, "seconds": dt,
               "iterations_per_second": steps / dt, "peak_rss_mb": _peak_mb(),
               "device": _device()})


def _inference(config_name: str, height: int, width: int, tile: int | None, queue) -> None:
    import torch
    from wall_arrays import wall_image

    from pirqa.model import Generator, GeneratorConfig, inpaint

    torch.manual_seed(0)
    g = Generator(GeneratorConfig.named(config_name)).to(_device()).eval()
    channels, mask = wall_image(height, width, seed=3)
    inpaint(g, channels[:, :, :512], mask[:, :512], tile=tile)  # warm-up
    base = _peak_mb()
    t = time.perf_counter()
    out = inpaint(g, channels, mask, tile=tile)
    dt = time.perf_counter() - t
    queue.put({"config": config_name, "shape": [height, width], "tile": tile, "seconds": dt,
               "peak_rss_mb": _peak_mb(), "rss_before_mb": base,
               "known_kept": bool((out[:, mask] == channels[:, mask]).all()),
               "device": _device()})


def _learning(steps: int, queue) -> None:
    import torch
    from wall_arrays import wall_image

    from pirqa.model import Generator, GeneratorConfig
    from pirqa.train import TrainConfig, evaluate, train

    train_walls = [(f"train{i}", *wall_image(64, 512, seed=i)) for i in range(6)]
    held_out = [(f"held{i}", *wall_image(64, 512, seed=100 + i)) for i in range(2)]
    config = TrainConfig(generator="tiny", crop_width=128, batch_size=4, max_steps=steps,
                         lr=1e-3, log_every=max(steps // 10, 1), checkpoint_every=10**9)
    log: list[dict] = []

    def progress(record: dict) -> None:
        log.append(record)
        print(json.dumps(record), file=sys.stderr, flush=True)

    torch.set_num_threads(1)  # a shared machine: more threads only spin
    t = time.perf_counter()
    result = train(config, train_walls, log=progress)
    dt = time.perf_counter() - t
    kwargs = {"n_windows": 12, "window": 32, "seed": 0, "context": 48}
    trained = evaluate(result.generator, held_out, **kwargs)
    torch.manual_seed(config.seed)
    untrained = evaluate(Generator(GeneratorConfig.named("tiny")), held_out, **kwargs)
    queue.put({"steps": steps, "train_seconds": dt, "log": log,
               "trained": trained, "untrained": untrained, "device": _device()})


def run(target, *args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, queue))
    p.start()
    result = queue.get()
    p.join()
    return result


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", choices=["speed", "learning"])
    ap.add_argument("--steps", type=int, default=300, help="learning-check iterations")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    results: dict = {"machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()}}
    if args.only in (None, "speed"):
        results["train"] = [run(_train_speed, "tiny", 5), run(_train_speed, "base", 2)]
        results["inference"] = [run(_inference, c, h, w, 1024)
                                for c in ("tiny", "base") for h, w in ((256, 4096), (384, 9353))]
    if args.only in (None, "learning"):
        learning = run(_learning, args.steps)
        t, u = learning["trained"], learning["untrained"]
        learning["passed"] = bool(t["score"] < 0.8 * u["score"]
                                  and t["score"] < 0.8 * t["baseline_score"])
        results["learning"] = learning
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
