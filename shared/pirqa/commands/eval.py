"""``pirqa eval``: the paper's evaluation protocol on a folder of structures, every method."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path


def register(sub) -> None:
    from pirqa.evaluation import DEFAULT_STEPS, METHODS, N_WINDOWS, PAPER_WINDOWS

    p = sub.add_parser(
        "eval", help="score every method with the paper's protocol (results.md, results.json)",
        description="Remove real-shaped holes from observed MCOP images, train the learned "
                    "methods on what is left, and score every method on the removed pixels "
                    "(paper §4.2: MAE/SSIM/PSNR/FID and Chamfer P/C/CD).")
    p.add_argument("--data", required=True, type=Path,
                   help="folder of MCOP .npz files, or of synthetic samples made by "
                        "`pirqa synth` (input.ply + footprint.geojson, projected here)")
    p.add_argument("--out-dir", required=True, type=Path,
                   help="where results.md, results.json and the trained models go")
    p.add_argument("--methods", default="all",
                   help=f"comma-separated, from {','.join(METHODS)} (default: all)")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"training iterations per learned method (default: {DEFAULT_STEPS})")
    p.add_argument("--seed", type=int, default=0, help="seeds the masks, windows and training")
    p.add_argument("--model", type=Path,
                   help="also score this trained generator as 'Ours (given model)'")
    p.add_argument("--windows", type=int, default=N_WINDOWS,
                   help=f"evaluation windows for FID (default: {N_WINDOWS}; the paper: "
                        f"{PAPER_WINDOWS}; 0: no FID)")
    p.add_argument("--window", type=int, default=None,
                   help="side of the stamped masks and windows (default: 128, or half the "
                        "image height for images under 256 rows)")
    p.add_argument("--generator", default="tiny",
                   choices=["tiny", "tiny-patchmatch", "tiny-course", "base"],
                   help="generator size of the learned methods (default: tiny)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--crop-width", type=int, default=256)
    p.add_argument("--device", help="cpu, cuda, ... (default: cuda if available)")
    p.add_argument("--pixel-size", type=float, default=None,
                   help="pixel size when projecting synthetic samples (default: 0.02 m, "
                        "coarser where a structure's guide needs it)")
    p.add_argument("--height-px", type=int, default=None,
                   help="image height when projecting synthetic samples (default: 256 or 384, "
                        "more where a structure's guide needs it)")
    p.set_defaults(func=run)


def load_eval_images(folder: Path, *, pixel_size: float | None = None,
                     height_px: int | None = None) -> list[tuple[str, object]]:
    """(id, McopImage) for every MCOP file and every synthetic sample under ``folder``."""
    from pirqa.errors import PirqaInputError
    from pirqa.io import read_cloud
    from pirqa.mcop import load_mcop, project_cloud
    from pirqa.mcop.footprint import load_footprint
    from pirqa.progress import step

    if not folder.is_dir():
        raise PirqaInputError("is not a folder", source=str(folder))
    images: list[tuple[str, object]] = []
    for path in sorted(folder.rglob("*.npz")):
        images.append((str(path.relative_to(folder).with_suffix("")), load_mcop(path)))
    samples = sorted({p.parent for p in folder.rglob("input.ply")
                      if (p.parent / "footprint.geojson").is_file()})
    for sample in samples:
        name = str(sample.relative_to(folder)) if sample != folder else sample.name
        with step(f"projecting {name}"):
            cloud = read_cloud(sample / "input.ply")
            footprint = load_footprint(sample / "footprint.geojson")
            images.append((name, project_cloud(cloud, footprint, pixel_size=pixel_size,
                                               height_px=height_px)))
    if not images:
        raise PirqaInputError("holds no MCOP .npz file and no synthetic sample (input.ply "
                              "with footprint.geojson)", source=str(folder))
    return images


def canonical_command(args) -> str:
    """The full command line that reproduces this run (every option spelled out)."""
    parts = ["pirqa", "eval", "--data", str(args.data), "--out-dir", str(args.out_dir),
             "--methods", args.methods, "--steps", str(args.steps), "--seed", str(args.seed),
             "--windows", str(args.windows), "--generator", args.generator,
             "--batch-size", str(args.batch_size), "--crop-width", str(args.crop_width),
             "--pixel-size", str(args.pixel_size)]
    for flag, value in (("--window", args.window), ("--height-px", args.height_px),
                        ("--model", args.model), ("--device", args.device)):
        if value is not None:
            parts += [flag, str(value)]
    return " ".join(shlex.quote(p) for p in parts)


def run(args) -> int:
    from pirqa.errors import PirqaInputError
    from pirqa.evaluation.harness import parse_methods, run_eval

    methods = parse_methods(args.methods)  # fail before any work on a typo
    if args.model is not None and not args.model.is_file():
        raise PirqaInputError("model file not found", source=str(args.model))
    if args.windows < 0:
        raise PirqaInputError("must be >= 0", source="--windows")
    images = load_eval_images(args.data, pixel_size=args.pixel_size, height_px=args.height_px)
    overrides = {"generator": args.generator, "batch_size": args.batch_size,
                 "crop_width": args.crop_width}
    if args.device:
        overrides["device"] = args.device
    command = canonical_command(args)
    report = run_eval(images, methods, out_dir=args.out_dir, seed=args.seed, steps=args.steps,
                      window=args.window, n_windows=args.windows, train_overrides=overrides,
                      model=args.model, command=command)
    print(Path(args.out_dir) / "results.md")
    ran = sum(1 for m in report["methods"] if m["status"] == "ok")
    print(f"pirqa eval: {ran} of {len(report['methods'])} methods scored", file=sys.stderr)
    return 0
