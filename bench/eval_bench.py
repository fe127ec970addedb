"""Evaluation benchmark: the paper's protocol (§4.2) for every method on synthetic structures.

``main(out_path)`` builds ``len(seeds)`` synthetic structures of each kind (wall, building,
tower; seeds never used to train the shipped model or by the tests), projects their eroded
inputs at 2 cm into 256-row MCOP images (the paper's resolution), and runs
:func:`pirqa.evaluation.harness.run_eval` on them with every method: 128-pixel stamps of
completeness 20..80 %, every learned method trained on the incomplete set with the same seed
and steps, the shipped model (when present) scored as "Ours (given model)", FID over the
evaluation windows. The default budget keeps the run under about 15 minutes on a 2-core CPU;
``--steps`` and ``--windows`` scale it up (the paper: 1M steps, 500 windows).

``out_path``: a ``.md`` file (the tables; ``results.json`` and the trained models go into a
folder of the same name without the suffix) or a folder.

Usage: python bench/eval_bench.py [OUT] [--steps 30] [--windows 200] [--seeds 200,201]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

STEPS = 30
WINDOWS = 200  # the issue: FID over >= 200 windows in `make bench` (the paper: 500)
SEEDS = (200, 201)
N_POINTS = 120_000
TRAIN = {"generator": "tiny", "batch_size": 2, "crop_width": 128}


def structures(seeds=SEEDS, *, n_points: int = N_POINTS, pixel_size: float | None = None,
               height_px: int = 256) -> list[tuple[str, object]]:
    """(id, McopImage) of the eroded inputs of synthetic structures of every kind."""
    from pirqa.mcop import parse_footprint, project_cloud
    from pirqa.synth import KINDS, make_structure

    images = []
    for kind in KINDS:
        for seed in seeds:
            sample = make_structure(kind, int(seed), n_points=n_points)
            image = project_cloud(sample.input, parse_footprint(sample.footprint),
                                  pixel_size=pixel_size, height_px=height_px)
            images.append((f"{kind}{seed}", image))
    return images


def shipped_model() -> Path | None:
    from pirqa.complete import default_model_path
    from pirqa.errors import PirqaInputError

    try:
        return default_model_path()
    except PirqaInputError:
        return None


def main(out_path: str | Path = "eval-bench.md", *, steps: int = STEPS,
         n_windows: int = WINDOWS, seeds=SEEDS, n_points: int = N_POINTS,
         methods: str = "all", model: str | Path | None = "shipped") -> dict:
    """Run the protocol and write the tables; returns the report (``results.json``)."""
    import torch

    from pirqa.evaluation.harness import run_eval

    if os.getloadavg()[0] >= (os.cpu_count() or 1):
        # a busy machine: two OpenMP threads spin against the other processes and run several
        # times slower than one (measured: 20 s vs 3 s a training step under a load of 9)
        torch.set_num_threads(1)
    out_path = Path(out_path)
    run_dir = out_path.with_suffix("") if out_path.suffix == ".md" else out_path
    if model == "shipped":
        model = shipped_model()
    t = time.perf_counter()
    images = structures(seeds, n_points=n_points)
    print(f"eval bench: {len(images)} structures projected in {time.perf_counter() - t:.0f} s",
          file=sys.stderr)
    command = (f"python bench/eval_bench.py {out_path} --steps {steps} --windows {n_windows} "
               f"--seeds {','.join(str(s) for s in seeds)} --points {n_points}")
    report = run_eval(images, methods, out_dir=run_dir, seed=0, steps=steps,
                      n_windows=n_windows, train_overrides=dict(TRAIN), model=model,
                      command=command)
    if out_path.suffix == ".md":
        shutil.copyfile(run_dir / "results.md", out_path)
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default="eval-bench.md")
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--windows", type=int, default=WINDOWS)
    parser.add_argument("--seeds", default=",".join(str(s) for s in SEEDS))
    parser.add_argument("--points", type=int, default=N_POINTS)
    parser.add_argument("--methods", default="all")
    parser.add_argument("--no-model", action="store_true",
                        help="do not score the shipped model")
    args = parser.parse_args()
    main(args.out, steps=args.steps, n_windows=args.windows,
         seeds=tuple(int(s) for s in args.seeds.split(",")), n_points=args.points,
         methods=args.methods, model=None if args.no_model else "shipped")
