"""Restoration quality against training steps, every method on the same held-out pixels.

    python bench/quality_bench.py --checkpoints 'ckpt/generator-*.pt' [--cases 64] \
        [--label NAME=FILE] [--no-fid] [--json out.json] [--markdown out.md]

Held-out synthetic structures (seeds 9301-9306: two walls, buildings and towers, never
trained on) are projected at 2 cm into 256-row MCOP images; ``--cases`` full-height crops of
128 columns get stamp-shaped holes (the images' own missing regions) hiding observed pixels;
every checkpoint, an untrained generator, OpenCV Telea and Navier-Stokes, PatchMatch (when
installed) and a mean fill complete the same crops (:mod:`pirqa.evaluation.heldout`). The
table gives each metric's mean, the FID over 4 windows of 64 pixels per case (256 windows
for 64 cases; the completion pasted into the truth, against the truth's same windows) and
the paired score difference against Telea with its bootstrap 95 % interval. A second
table scores the completed structures on the pixels erosion removed against the intact truth
(the issue's bar: geometry within 2 % of Telea, colour bias under 10/255, spread ratio
0.6-1.4). With ``--adapt-seconds S`` each named model is also scored there after the site
adaptation ``pirqa complete`` runs before inpainting (``train.adapt``, S seconds on the
structure's own observed pixels): on whole structures only, since the adaptation trains on
every observed pixel, the crops' hidden ones included.
"""

from __future__ import annotations

import argparse
import glob
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

HELD_OUT = (("wall", 9301), ("building", 9302), ("tower", 9303),
            ("wall", 9304), ("building", 9305), ("tower", 9306))


def held_out_images(height_px: int = 256):
    from pirqa.mcop import parse_footprint, project_cloud
    from pirqa.mcop.project import assemble, plan_camera, project_kernel
    from pirqa.synth import make_structure

    out = []
    for kind, seed in HELD_OUT:
        s = make_structure(kind, seed=seed, height_m=2.2, n_points=120_000)
        fp = parse_footprint(s.footprint)
        image = project_cloud(s.input, fp, height_px=height_px)
        cam = plan_camera(s.input, fp, height_px=height_px)
        observed = assemble(s.input, fp, cam, *project_kernel(s.input.xyz, cam))
        truth_xyz = (s.truth.world() - s.input.origin).astype(np.float32)
        from pirqa.cloud import PointCloud

        truth = PointCloud(xyz=truth_xyz, origin=s.input.origin, colors=s.truth.colors)
        full = assemble(truth, fp, cam, *project_kernel(truth.xyz, cam))
        out.append((f"{kind}{seed}", image, observed, full))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoints", action="append", default=[],
                    help="generator files or globs (the step is read from generator-<step>.pt)")
    ap.add_argument("--cases", type=int, default=64)
    ap.add_argument("--label", action="append", default=[],
                    help="NAME=FILE: a generator under a name of its own (ablations)")
    ap.add_argument("--no-fid", action="store_true")
    ap.add_argument("--adapt-seconds", type=float, default=0.0,
                    help="also score, on the whole structures only, each --label/--checkpoints "
                         "model after the site adaptation `pirqa complete` runs (train.adapt "
                         "on the structure's own observed pixels, this many seconds each)")
    ap.add_argument("--json")
    ap.add_argument("--markdown")
    args = ap.parse_args(argv)

    import torch

    from pirqa.evaluation import baselines
    from pirqa.evaluation.heldout import (
        Case,
        case_metrics,
        classical_methods,
        make_cases,
        model_method,
        score_methods,
    )
    from pirqa.model import Generator, GeneratorConfig, load_generator

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    images = held_out_images()
    # the eroded images are 70-80 % unobserved: crops need only a fifth of their pixels seen
    cases = make_cases([(i, img) for i, img, _, _ in images], n=args.cases, seed=0,
                       min_known=0.2)
    classical = ["telea", "ns", "quilt", "mean"]
    if hasattr(baselines, "patchmatch_inpaint"):
        classical.insert(2, "patchmatch")
    methods = {**classical_methods(classical),
               "untrained": model_method(Generator(GeneratorConfig.named("tiny")), tile=512)}
    files = sorted({f for spec in args.checkpoints for f in glob.glob(spec)})
    generators = {}
    for f in files:
        m = re.search(r"(\d+)", Path(f).stem)
        generators[f"step {int(m.group(1))}" if m else Path(f).stem] = load_generator(f)
    for spec in args.label:
        name, _, f = spec.partition("=")
        generators[name] = load_generator(f)
    for name, gen in generators.items():
        methods[name] = model_method(gen, tile=512)
    fid = None
    if not args.no_fid:
        from pirqa.evaluation.metrics import InceptionFeatures

        fid = InceptionFeatures()
    scores = score_methods(cases, methods, fid=fid)
    table = scores.table("telea")
    # the structures whole, on the pixels erosion removed
    whole = {}
    for name, method in methods.items():
        rows = []
        for sid, _, observed, full in images:
            region = ~observed.mask & full.mask
            out = method(observed.channels, observed.mask)
            rows.append(case_metrics(Case(sid, 0, full.channels, observed.mask, region), out))
        whole[name] = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
    # after the site adaptation (whole structures only: the adaptation trains on every
    # observed pixel, the crops' hidden ones included, so scoring it on crops would leak)
    adapted: dict[str, list[dict]] = {}
    if args.adapt_seconds > 0:
        from pirqa.train import adapt

        for name, gen in generators.items():
            rows, runs = [], []
            for sid, _, observed, full in images:
                res = adapt(gen, observed, budget_s=args.adapt_seconds)
                region = ~observed.mask & full.mask
                out = model_method(res.generator.eval(), tile=512)(observed.channels,
                                                                   observed.mask)
                rows.append(case_metrics(Case(sid, 0, full.channels, observed.mask, region),
                                         out))
                runs.append({"structure": sid, **res.to_dict()})
                print(f"adapted {name} on {sid}: {res.steps} steps, {res.seconds:.0f} s, "
                      f"{res.score_before} -> {res.score_after}, adopted {res.adopted}",
                      flush=True)
            label = f"{name} + {args.adapt_seconds:.0f} s adaptation"
            whole[label] = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
            adapted[label] = runs
    lines = ["| method | depth MAE | far | colour bias /255 | spread ratio | SSIM |",
             "|---|---|---|---|---|---|"]
    for name, v in whole.items():
        lines.append(f"| {name} | {v['depth_mae'] * 100:.2f} cm | {v['depth_far'] * 100:.2f} cm"
                     f" | {v['color_bias']:.1f} | {v['spread_ratio']:.2f} | {v['ssim']:.3f} |")
    report = {"cases": len(cases), "seconds": time.perf_counter() - t0,
              "held_out": scores.summary(), "whole": whole,
              "vs_telea": {m: scores.paired(m, "telea") for m in scores.methods},
              "adaptation": adapted}
    text = (f"Held-out crops ({len(cases)}, stamp-shaped holes):\n\n{table}\n\n"
            f"Whole structures, pixels erosion removed:\n\n" + "\n".join(lines) + "\n")
    report["markdown"] = text
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    if args.markdown:
        Path(args.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
