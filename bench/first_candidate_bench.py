"""How much fine-tuning does a team's first candidate need to win the promotion gate? (issue 16)

Data: two eroded synthetic towers (``pirqa synth`` seeds 9500 and 9501, never used for the
shipped model), as a ``project`` job makes them: the cloud through PLY, cropped to the
footprint (1.5 m), projected into 256 rows (pixel 2.1 and 2.3 cm, the size that holds each
guide) with the footprint's expected height as the guide. Each image's last quarter of
columns is held out, as the trainer does (``held_out`` 0.25). For each training seed and step
count, the shipped model is fine-tuned on the training columns with the trainer's default
recipe (``ours_cpu``, batch 4, 128-column crops: what a ``train`` job with ``init_from:
active`` does for a team with no model of its own) and judged by
:func:`pirqa.evaluation.gate.judge` against the shipped model and OpenCV Telea on 16 and on
48 held-out cases (``eval_windows``; the case seed is the training seed, as in the job).
``tests/integration/test_first_candidate.py`` runs one of these (48 steps, 48 cases, seed 0)
over the API.

Usage: OMP_NUM_THREADS=1 python bench/first_candidate_bench.py [--steps 24,48] [--seeds 3] \
    [--method ours_cpu]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

TOWERS = {9500: 0.021, 9501: 0.023}  # seed -> the pixel size that holds its guide in 256 rows


def images(folder: Path) -> list:
    from pirqa.io import read_cloud, write_cloud
    from pirqa.mcop import crop_to_footprint, parse_footprint, project_cloud
    from pirqa.synth import make_structure

    out = []
    for seed, pixel in TOWERS.items():
        sample = make_structure("tower", seed=seed)
        path = folder / f"tower{seed}.ply"
        write_cloud(path, sample.input)
        footprint = parse_footprint(sample.footprint)
        cloud = crop_to_footprint(read_cloud(path), footprint, buffer_m=1.5)
        image = project_cloud(cloud, footprint, pixel_size=pixel, height_px=256,
                              guide=footprint.expected_height_m, camera_distance=0.25)
        out.append((f"tower{seed}", image.channels, image.mask))
    return out


def run(steps: list[int], seeds: int, method: str = "ours_cpu") -> list[dict]:
    import torch

    from pirqa.complete import default_model_path
    from pirqa.evaluation import gate
    from pirqa.model import load_generator
    from pirqa.train import TrainConfig, train
    from services.trainer.training import split_columns

    torch.set_num_threads(1)
    train_items, eval_items = [], []
    with tempfile.TemporaryDirectory() as folder:
        data = images(Path(folder))
    for image_id, ch, mask in data:
        (tc, tm), (ec, em) = split_columns(ch, mask, 0.25)
        train_items.append((image_id, tc, tm))
        eval_items.append((image_id, ec, em))
    blob = default_model_path().read_bytes()
    shipped = load_generator(blob)
    from pirqa.train import named_config

    name = named_config(shipped)  # train the shipped model's own configuration
    runs = []
    for seed in range(seeds):
        for n_steps in steps:
            config = TrainConfig.for_method(method, generator=name, crop_width=128,
                                            batch_size=4, seed=seed, device="cpu",
                                            max_steps=n_steps, log_every=10**6,
                                            checkpoint_every=10**6)
            t0 = time.monotonic()
            candidate = train(config, train_items, init_from=blob).generator
            train_s = time.monotonic() - t0
            for n_cases in (gate.MIN_WINDOWS, 48):
                scores = gate.heldout_scores(
                    eval_items, gate.gate_methods(candidate, {"shipped": shipped}, tile=128),
                    n_cases=n_cases, width=128, seed=seed)
                decision = gate.judge(scores, seed=seed)
                runs.append({"seed": seed, "steps": n_steps, "method": method,
                             "train_s": round(train_s, 1),
                             **decision.as_dict()})
                print(json.dumps({k: runs[-1][k] for k in ("seed", "steps", "train_s",
                                                           "n_windows", "promote", "reason")}),
                      file=sys.stderr, flush=True)
    return runs


def markdown(runs: list[dict]) -> str:
    """One table per case count, in the gate benchmark's format."""
    from gate_bench import markdown as gate_table

    parts = []
    for n in sorted({r["n_windows"] for r in runs}):
        parts += [f"{n} held-out cases:", "", gate_table({"runs": [r for r in runs
                                                                  if r["n_windows"] == n]}), ""]
    return "\n".join(parts)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", default="24,48")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--method", default="ours_cpu", help="the train job's recipe")
    ap.add_argument("--json")
    args = ap.parse_args()
    runs = run([int(s) for s in args.steps.split(",")], args.seeds, args.method)
    if args.json:
        Path(args.json).write_text(json.dumps(runs, indent=2))
    print(markdown(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
