"""``pirqa synth``: a synthetic eroded structure, its ground truth and its footprint."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pirqa.errors import PirqaInputError

# pirqa.synth.KINDS, written out so that building the CLI does not import NumPy (a unit test
# keeps the two equal)
KINDS = ("wall", "building", "tower")


def _points(text: str) -> int:
    try:
        value = int(float(text.replace("_", "").replace(",", "")))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of points") from None
    return value


def register(sub) -> None:
    p = sub.add_parser("synth", help="make a synthetic eroded structure with its ground truth")
    p.add_argument("--kind", required=True, choices=KINDS, help="what to build")
    p.add_argument("--seed", required=True, type=int, help="random seed (same seed, same sample)")
    p.add_argument("--points", type=_points, default=None,
                   help="about how many points the complete structure should have "
                        "(default: its natural size at one point per 2 cm x 2 cm)")
    p.add_argument("--height", type=float, default=None,
                   help="intact design height in metres (eave height for buildings)")
    p.add_argument("--thickness", type=float, default=None, help="wall thickness in metres")
    p.add_argument("--shadows", action="store_true",
                   help="darken random patches of the input and flag them as shadowed")
    p.add_argument("--out-dir", required=True, type=Path,
                   help="folder for input.ply, truth.ply and footprint.geojson")
    p.set_defaults(func=run)


def run(args) -> int:
    from pirqa.io import write_cloud
    from pirqa.progress import step
    from pirqa.synth import make_structure

    out: Path = args.out_dir
    if out.exists() and not out.is_dir():
        raise PirqaInputError("exists and is not a folder", source=str(out))
    with step(f"building a synthetic {args.kind}"):
        sample = make_structure(args.kind, args.seed, n_points=args.points,
                                height_m=args.height, thickness_m=args.thickness,
                                shadows=args.shadows)
    out.mkdir(parents=True, exist_ok=True)
    with step(f"writing {out}"):
        write_cloud(out / "input.ply", sample.input)
        write_cloud(out / "truth.ply", sample.truth)
        (out / "footprint.geojson").write_text(json.dumps(sample.footprint, indent=1) + "\n")
    props = sample.footprint["features"][0]["properties"]
    n_in, n_truth = len(sample.input), len(sample.truth)
    print(f"{args.kind} seed {args.seed}: input {n_in:,} of {n_truth:,} points "
          f"({n_in / n_truth:.0%} kept), height {props['expected_height_m']:.2f} m, "
          f"thickness {props['thickness_m']:.2f} m -> {out}/")
    return 0
