"""Site adaptation's adoption rule, side by side on one fine-tune per structure.

    python bench/adapt_bench.py --model training-state/warmup-step1300.pt [--steps 150] \
        [--every 25] [--json out.json] [--png out.png]

For each held-out synthetic structure (the two of ``tests/unit/test_complete_quality.py``,
80 000 points, and the six of ``bench/quality_bench.py``, 120 000 points: seeds never trained
on) the model is adapted once with ``pirqa.train.adapt`` (``--steps`` fixed steps, a budget
it cannot exhaust, so the run is deterministic), its held-out blocks scoring a snapshot every
``--every`` steps. One trajectory gives both rules:

- **final**: the rule before this change (the last step is adopted if its held-out score,
  colour MAE + depth error in units of the crop's depth spread, beats the start's);
- **best snapshot**: what ``adapt`` returns now (the snapshot with the best adoption score,
  ``train.adaptation_score``: geometry, colour bias and texture, if better than the start's
  and its geometry within 1 % of the start's).

Each is scored on the pixels erosion removed against the intact truth, with the test's bar:
depth MAE and Chamfer CD within 2 % of OpenCV Telea's, depth far from the evidence better than
Telea's, colour bias <= 10/255, local spread ratio 0.6-1.4 (the issue's band).
``--fid-per-case N`` adds FID over N windows per structure around the pixels erosion removed.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np


def structures():
    from pirqa.cloud import PointCloud
    from pirqa.mcop import parse_footprint
    from pirqa.mcop.project import assemble, plan_camera, project_kernel
    from pirqa.synth import make_structure

    sets = [(("wall", 9301), ("tower", 9303)), 80_000, "test"], \
        [(("wall", 9301), ("building", 9302), ("tower", 9303), ("wall", 9304),
          ("building", 9305), ("tower", 9306)), 120_000, "bench"]
    for kinds, n_points, label in sets:
        for kind, seed in kinds:
            s = make_structure(kind, seed=seed, n_points=n_points, height_m=2.2)
            fp = parse_footprint(s.footprint)
            observed = s.input
            truth = PointCloud(xyz=(s.truth.world() - observed.origin).astype(np.float32),
                               origin=observed.origin, colors=s.truth.colors, crs=s.truth.crs)
            cam = plan_camera(observed, fp, height_px=256)
            image = assemble(observed, fp, cam, *project_kernel(observed.xyz, cam))
            full = assemble(truth, fp, cam, *project_kernel(truth.xyz, cam))
            yield f"{label}:{kind}{seed}", observed, truth, image, full


def score(image, full, observed, truth, channels) -> dict:
    from pirqa.complete import completed_image, merge, synthesised_points
    from pirqa.evaluation.heldout import Case, case_metrics
    from pirqa.evaluation.metrics import chamfer

    region = ~image.mask & full.mask
    done = completed_image(image, channels)
    m = case_metrics(Case("s", 0, full.channels, image.mask, region), done.channels)
    xyz, rgb, _, _ = synthesised_points(image, done, observed)
    row = {k: float(m[k]) for k in ("depth_mae", "depth_far", "color_bias", "spread_ratio",
                                    "ssim")}
    row["cd"] = float(chamfer(merge(observed, xyz, rgb).world(), truth.world())["CD"])
    return row, done.channels


def completed(image, channels):
    from pirqa.complete import completed_image

    return completed_image(image, channels).channels


def passes(row: dict, telea: dict, spread=(0.6, 1.4)) -> bool:
    return (row["depth_mae"] <= 1.02 * telea["depth_mae"] and row["cd"] <= 1.02 * telea["cd"]
            and row["depth_far"] < telea["depth_far"]
            and row["color_bias"] <= 10.0
            and spread[0] <= row["spread_ratio"] <= spread[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--every", type=int, default=25)
    ap.add_argument("--lr", type=float, default=None, help="the fine-tune's learning rate "
                    "(default: adapt's own)")
    ap.add_argument("--only", default="", help="comma-separated structure labels")
    ap.add_argument("--all-snapshots", action="store_true",
                    help="score every snapshot on the whole structure too")
    ap.add_argument("--json")
    ap.add_argument("--png", help="a strip per structure: truth, Telea, start, final, best")
    ap.add_argument("--fid-per-case", type=int, default=0,
                    help="also FID over this many 64-pixel windows per structure, centred on "
                         "pixels erosion removed (the completion pasted into the truth, "
                         "against the truth's same windows): Telea, NS, PatchMatch, course "
                         "quilting, the start, both rules")
    args = ap.parse_args(argv)

    import torch

    from pirqa.evaluation.baselines import opencv_inpaint
    from pirqa.model import inpaint, load_generator
    from pirqa.train import CPU_RECIPE, adapt

    torch.set_num_threads(1)
    start = load_generator(args.model)
    config = None
    if args.lr is not None:
        from dataclasses import replace

        config = replace(CPU_RECIPE, lambda_adv=0.0, use_sim=False, batch_size=2, lr=args.lr,
                         max_steps=10**9, checkpoint_every=10**9, log_every=5, seed=0)
    rows, strips, fid_cases, fid_outputs = [], [], [], {}
    only = {s for s in args.only.split(",") if s}
    for sid, observed, truth, image, full in structures():
        if only and sid not in only:
            continue
        t0 = time.perf_counter()
        telea, telea_ch = score(image, full, observed, truth,
                                opencv_inpaint(image.channels, image.mask))
        base, base_ch = score(image, full, observed, truth,
                              inpaint(start, image.channels, image.mask, tile=512))
        snaps: dict[int, dict] = {}

        def keep(step, held_out, g, snaps=snaps):
            snaps[step] = {"score": held_out["score"], "held_out": held_out,
                           "state": copy.deepcopy(g.state_dict())}

        res = adapt(start, image, budget_s=10_000.0, max_steps=args.steps,
                    snapshot_every=args.every, on_snapshot=keep, config=config)
        row = {"structure": sid, "telea": telea, "start": base, "adapt": res.to_dict(),
               "seconds": 0.0}
        chans = {"start": base_ch}
        row["held_out"] = {k: {m: round(float(v), 4) for m, v in d["held_out"].items()}
                           for k, d in snaps.items()}
        if args.all_snapshots:
            row["snapshots"] = {}
            for k, d in snaps.items():
                g = copy.deepcopy(start)
                g.load_state_dict(d["state"])
                row["snapshots"][k], _ = score(image, full, observed, truth,
                                               inpaint(g.eval(), image.channels, image.mask,
                                                       tile=512))
                print(f"  step {k}: held-out {row['held_out'][k]}\n    whole "
                      f"{ {m: round(v, 4) for m, v in row['snapshots'][k].items()} }",
                      flush=True)
        if res.steps:
            last = max(snaps)
            g = copy.deepcopy(start)
            g.load_state_dict(snaps[last]["state"])
            # the rule before: the last step, adopted if its held-out score (colour MAE +
            # depth error in units of the crop's depth spread) beats the start's
            final_adopted = snaps[last]["held_out"]["score"] < res.held_out[0]["score"]
            row["final"], ch = (score(image, full, observed, truth,
                                      inpaint(g.eval(), image.channels, image.mask, tile=512))
                                if final_adopted else (base, base_ch))
            chans["final"] = ch
            row["final_adopted"] = bool(final_adopted)
            row["best"], chans["best"] = (
                score(image, full, observed, truth,
                      inpaint(res.generator, image.channels, image.mask, tile=512))
                if res.adopted else (base, base_ch))
        else:
            row["final"] = row["best"] = base
            row["final_adopted"] = False
            chans["final"] = chans["best"] = base_ch
        for k in ("start", "final", "best"):
            row[f"{k}_passes"] = passes(row[k], telea)
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "adapt"}), flush=True)
        print(f"  {sid}: steps {res.steps}, before {res.score_before}, curve "
              f"{[(s, round(v, 4)) for s, v in res.curve]}, best step {res.best_step} "
              f"({res.reason})", flush=True)
        if args.png:
            strips.append((sid, full, image, telea_ch, chans))
        if args.fid_per_case:
            from pirqa.evaluation.heldout import Case, classical_methods

            fid_cases.append(Case(sid, 0, full.channels, image.mask, ~image.mask & full.mask))
            for name, method in classical_methods(["telea", "ns", "patchmatch",
                                                   "quilt"]).items():
                fid_outputs.setdefault(name, []).append(
                    completed(image, method(image.channels, image.mask)))
            for name in ("start", "final", "best"):
                fid_outputs.setdefault(name, []).append(chans[name])

    def fmt(r):
        return (f"{r['depth_mae'] * 100:.2f} | {r['cd'] * 100:.2f} | {r['color_bias']:.1f} | "
                f"{r['spread_ratio']:.2f} | {r['ssim']:.3f}")

    lines = ["| structure | method | depth MAE cm | CD cm | colour bias | spread | SSIM | bar |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['structure']} | Telea | {fmt(r['telea'])} | |")
        a = r["adapt"]
        kept = "adopted" if r["final_adopted"] else "kept start"
        for k, label in (("start", "start, no adaptation"), ("final", f"final rule ({kept})"),
                         ("best", f"best snapshot (step {a['best_step']})")):
            lines.append(f"| | {label} | {fmt(r[k])} | {'pass' if r[f'{k}_passes'] else 'FAIL'} |")
    text = "\n".join(lines)
    fid_scores = {}
    if fid_cases:
        from pirqa.evaluation.heldout import score_methods
        from pirqa.evaluation.metrics import InceptionFeatures

        def replay(outputs):
            it = iter(outputs)
            return lambda channels, mask: next(it)

        scored = score_methods(fid_cases, {k: replay(v) for k, v in fid_outputs.items()},
                               fid=InceptionFeatures(), fid_per_case=args.fid_per_case)
        fid_scores = {"windows": scored.fid_windows, **scored.fid}
        text += (f"\n\nFID over {scored.fid_windows} windows of 64 pixels around the pixels "
                 "erosion removed:\n\n| method | FID |\n|---|---|\n"
                 + "\n".join(f"| {k} | {v:.1f} |" for k, v in scored.fid.items()))
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "steps": args.steps,
                                               "every": args.every, "lr": args.lr,
                                               "rows": rows, "fid": fid_scores,
                                               "markdown": text}, indent=1))
    if args.png and strips:
        write_png(args.png, strips)
    return 0


def write_png(path: str, strips) -> None:
    """Per structure, rows of colour: truth, observed, Telea, start, final rule, best snapshot
    (the first 768 columns with the most restored pixels)."""
    from PIL import Image

    tiles = []
    for _sid, full, image, telea_ch, chans in strips:
        region = ~image.mask & full.mask
        w = min(768, region.shape[1])
        counts = np.convolve(region.sum(axis=0), np.ones(w), mode="valid")
        c0 = int(np.argmax(counts))
        panels = [full.channels, np.where(image.mask[None], image.channels, 0.0), telea_ch,
                  chans["start"], chans["final"], chans["best"]]
        for ch in panels:
            rgb = np.clip(np.moveaxis(ch[:3, :, c0:c0 + w], 0, -1), 0, 1)
            tiles.append((rgb * 255).astype(np.uint8))
            tiles.append(np.full((4, w, 3), 255, np.uint8))
        tiles.append(np.full((12, w, 3), 0, np.uint8))
    width = max(t.shape[1] for t in tiles)
    tiles = [np.pad(t, ((0, 0), (0, width - t.shape[1]), (0, 0))) for t in tiles]
    Image.fromarray(np.concatenate(tiles, axis=0)).save(path)


if __name__ == "__main__":
    sys.exit(main())
