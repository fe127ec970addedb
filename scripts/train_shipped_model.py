"""Make the shipped demo model: a ``tiny`` generator trained on synthetic eroded structures.

    python scripts/train_shipped_model.py --steps N [--work /tmp/shiptrain]

1. Training data: the eroded inputs of ``pirqa synth`` structures, seeds 100-107, one wall,
   one building and one tower per seed (24 structures), intact heights 1.6-3.0 m, projected
   at 2 cm into 256-row MCOP images. No truth is used: training is self-supervised.
2. ``pirqa train --method ours_cpu --config tiny --seed 0`` (``--adv-start`` sets where the
   adversarial fine-tune starts; checkpoints in the work folder, snapshots every 200 steps;
   re-running resumes).
3. The generator of the last checkpoint is written to ``shared/pirqa/models/pirqa-tiny-synth.pt``.

The model shipped since 2026-12-21 is step 800 of this script (``--steps 800 --adv-start 800``)
continued for 500 steps with ``pirqa train --method ours_cpu_warmup --init-from ...`` on the
same images (``training-state/README.md``).

Seeds from 9000 up are never used for training: the demo and the held-out tests use them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TRAIN_SEEDS = range(100, 108)
KINDS = ("wall", "building", "tower")


def make_data(folder: Path) -> list[Path]:
    from pirqa.mcop import parse_footprint, project_cloud, save_mcop
    from pirqa.synth import make_structure

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in TRAIN_SEEDS:
        rng = np.random.default_rng(seed)
        for kind in KINDS:
            path = folder / f"{kind}_{seed}.npz"
            if not path.exists():
                s = make_structure(kind, seed=seed, height_m=float(rng.uniform(1.6, 3.0)))
                image = project_cloud(s.input, parse_footprint(s.footprint), height_px=256)
                save_mcop(path, image)
            paths.append(path)
    return paths


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--work", default="/tmp/shiptrain")
    ap.add_argument("--method", default="ours_cpu")
    ap.add_argument("--adv-start", type=int, default=None)
    ap.add_argument("--export-only", action="store_true",
                    help="only write the generator of the last checkpoint")
    args = ap.parse_args()
    work = Path(args.work)
    data = work / "d256"
    ckpt = work / "ckpt"
    if not args.export_only:
        make_data(data)
        cmd = [sys.executable, "-m", "pirqa.cli", "train", "--data", str(data), "--out",
               str(ckpt), "--method", args.method, "--config", "tiny",
               "--steps", str(args.steps), "--checkpoint-every", "25", "--log-every", "5",
               "--keep-every", "200", "--seed", "0"]
        if args.adv_start is not None:
            cmd += ["--adv-start", str(args.adv_start)]
        if (ckpt / "last.pt").exists():
            cmd.append("--resume")
        # one thread: on a shared 2-core machine two threads ran ~10x slower per step
        subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    from pirqa.model import load_generator, save_generator

    generator = load_generator(ckpt / "last.pt")
    out = ROOT / "shared" / "pirqa" / "models" / "pirqa-tiny-synth.pt"
    out.write_bytes(save_generator(generator))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
