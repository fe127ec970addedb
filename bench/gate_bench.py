"""The promotion gate's decisions on seeded training runs (issue 16).

Data: eroded synthetic walls (``pirqa synth``, seeds 9400-9403, never used for the shipped
model), projected at 2 cm into 128-row MCOP images; each image's last quarter of columns is
held out, as the trainer does. For each seed, two candidates are trained from scratch with
the trainer's settings (``ours_no_sim``, patch bank windows sized to the image): a 2-step
one (the issue's member job) and a ``--steps`` one. Each is judged by
:func:`pirqa.evaluation.gate.judge` against the shipped model and OpenCV Telea on the same 16
held-out cases (:mod:`pirqa.evaluation.heldout`: 128-column crops with stamp-shaped hidden
pixels). The report gives, per run and reference, the paired mean difference (reference -
candidate; positive = candidate better), its bootstrap 95 % interval and the per-case spread,
and the decision.

Usage: OMP_NUM_THREADS=1 python bench/gate_bench.py [--steps 120] [--seeds 5] [--json out]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
HEIGHT = 128  # rows: a 1.2 m wall at 2 cm (256 rows trains ~4x slower on a shared CPU)


def images() -> list[tuple[str, np.ndarray, np.ndarray]]:
    from pirqa.mcop import parse_footprint, project_cloud
    from pirqa.synth import make_structure

    out = []
    for seed in range(9400, 9404):
        s = make_structure("wall", seed=seed, height_m=1.2)
        image = project_cloud(s.input, parse_footprint(s.footprint), height_px=HEIGHT)
        out.append((f"wall{seed}", image.channels, image.mask))
    return out


def run(steps: int, seeds: int) -> dict:
    import torch

    from pirqa.complete import default_model_path
    from pirqa.evaluation import gate
    from pirqa.model import load_generator
    from pirqa.train import TrainConfig, train
    from services.trainer.tasks import train_window
    from services.trainer.training import split_columns

    torch.set_num_threads(1)
    data = images()
    train_items, eval_items = [], []
    for image_id, ch, mask in data:
        (tc, tm), (ec, em) = split_columns(ch, mask, 0.25)
        train_items.append((image_id, tc, tm))
        eval_items.append((image_id, ec, em))
    height = data[0][1].shape[1]
    shipped = load_generator(default_model_path())
    runs = []
    for seed in range(seeds):
        config = TrainConfig.for_method("ours_no_sim", generator="tiny", crop_width=96,
                                        batch_size=2, seed=seed, device="cpu")
        window = train_window(train_items, height, None, min_known=config.min_known)
        for n_steps in (2, steps):
            t0 = time.monotonic()
            cfg = TrainConfig.for_method("ours_no_sim", generator="tiny", crop_width=96,
                                         batch_size=2, seed=seed, device="cpu",
                                         max_steps=n_steps, window=window,
                                         log_every=max(1, n_steps // 4))
            result = train(cfg, train_items)
            trained_s = time.monotonic() - t0
            scores = gate.heldout_scores(
                eval_items, gate.gate_methods(result.generator, {"shipped": shipped}, tile=256),
                n_cases=gate.MIN_WINDOWS, width=128, seed=seed)
            decision = gate.judge(scores, seed=seed)
            runs.append({"seed": seed, "steps": n_steps, "train_s": round(trained_s, 1),
                         "window": window, "eval_width": 128,
                         "scores": {k: float(v.mean()) for k, v in scores.items()},
                         **decision.as_dict()})
            print(json.dumps(runs[-1]["comparisons"][0] | {"seed": seed, "steps": n_steps,
                                                           "promote": decision.promote}),
                  file=sys.stderr, flush=True)
    return {"images": [i for i, _, _ in data], "height": height, "runs": runs}


def markdown(report: dict) -> str:
    lines = ["| seed | steps | reference | candidate | reference score | paired diff "
             "(ref - cand) | 95 % interval | per-window sd | wins | promoted |",
             "|---:|---:|---|---:|---:|---:|---|---:|---|---|"]
    for r in report["runs"]:
        for c in r["comparisons"]:
            lines.append(f"| {r['seed']} | {r['steps']} | {c['reference']} | "
                         f"{c['candidate_mean']:.4f} | {c['reference_mean']:.4f} | "
                         f"{c['mean_diff']:+.4f} | [{c['ci_low']:+.4f}, {c['ci_high']:+.4f}] | "
                         f"{c['diff_std']:.4f} | {'yes' if c['wins'] else 'no'} | "
                         f"{'yes' if r['promote'] else 'no'} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args()
    report = run(args.steps, args.seeds)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
