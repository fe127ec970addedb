"""``pirqa train``: train the MCOP completer on a folder of MCOP files (no ground truth)."""

from __future__ import annotations

import glob
import json
import os
import sys
from pathlib import Path

METHOD_ALIASES = {"patch": "ours", "mask": "uair"}


def register(sub) -> None:
    p = sub.add_parser("train", help="train the completion network on MCOP images",
                       description="Self-supervised training of the MCOP completer (paper §3.2).")
    p.add_argument("--data", required=True, action="append",
                   help="folder of MCOP .npz files, or a glob; may be given several times")
    p.add_argument("--out", required=True, help="checkpoint folder (last.pt, generator.pt)")
    p.add_argument("--config", default="tiny",
                   choices=["tiny", "tiny-patchmatch", "tiny-course", "base"],
                   help="generator size (default: tiny; tiny-patchmatch, tiny-course: tiny "
                        "refining a PatchMatch or a course-quilting colour fill)")
    p.add_argument("--method", default="ours_cpu",
                   help="ours_cpu (default: the CPU-first recipe), ours_cpu_no_sim, uair_cpu, "
                        "ssii_patch_cpu, reconstruction, ours_cpu_warmup (the shipped model's "
                        "last 500 steps); the paper's schedule: ours (= patch), "
                        "uair (= mask), ssii_patch, ours_no_sim, ours_no_reg")
    p.add_argument("--steps", "--iterations", dest="steps", type=int, default=10_000,
                   help="train up to this iteration (default: 10000)")
    p.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT",
                   help="continue from OUT/last.pt, or from the given training checkpoint")
    p.add_argument("--init-from", help="a generator checkpoint to fine-tune from")
    p.add_argument("--eval-data", action="append",
                   help="held-out MCOP files (folder or glob) scored at the end")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--crop-width", type=int, default=None,
                   help="columns per training crop (default: the method's)")
    p.add_argument("--adv-start", type=int, default=None,
                   help="reconstruction warm-up steps before the adversarial terms "
                        "(default: the method's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--keep-every", type=int, default=0,
                   help="also keep generator-<step>.pt every so many steps (quality curves)")
    p.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    p.set_defaults(func=run)


def mcop_files(specs: list[str]) -> list[Path]:
    """MCOP files named by folders and globs, sorted and without duplicates."""
    from pirqa.errors import PirqaInputError

    found: set[Path] = set()
    for spec in specs:
        if os.path.isdir(spec):
            found.update(Path(spec).rglob("*.npz"))
        else:
            found.update(Path(p) for p in glob.glob(spec, recursive=True))
    if not found:
        raise PirqaInputError("no MCOP files found", source=", ".join(specs))
    return sorted(found)


def load_images(specs: list[str]) -> list[tuple[str, object]]:
    from pirqa.mcop import load_mcop

    files = mcop_files(specs)
    root = Path(os.path.commonpath([str(f.parent) for f in files]))
    return [(str(f.relative_to(root).with_suffix("")), load_mcop(f)) for f in files]


class _ResumeFrom:
    """Read ``last.pt`` from an explicit checkpoint once, write into the output folder."""

    def __init__(self, source: Path, out):
        self.source, self.out = source, out

    def read(self, name: str):
        from pirqa.train import LAST

        if name == LAST:
            return self.source.read_bytes()
        return self.out.read(name)

    def write(self, name: str, data: bytes) -> None:
        self.out.write(name, data)


def run(args) -> int:
    from pirqa.errors import PirqaInputError
    from pirqa.train import LAST, CheckpointIO, DirectoryCheckpoints, TrainConfig, train

    method = METHOD_ALIASES.get(args.method, args.method)
    optional = {k: v for k, v in (("crop_width", args.crop_width),
                                  ("adv_start", args.adv_start)) if v is not None}
    config = TrainConfig.for_method(
        method, generator=args.config, max_steps=args.steps, batch_size=args.batch_size,
        seed=args.seed, checkpoint_every=args.checkpoint_every, log_every=args.log_every,
        keep_every=args.keep_every,
        device=args.device, **optional)
    out = DirectoryCheckpoints(args.out)
    store: CheckpointIO = out
    if args.resume is None and (Path(args.out) / LAST).exists():
        raise PirqaInputError("already holds a training checkpoint; pass --resume to continue "
                              "it or choose another --out", source=args.out)
    if args.resume:
        source = Path(args.resume)
        if not source.is_file():
            raise PirqaInputError("checkpoint not found", source=args.resume)
        store = _ResumeFrom(source, out)
    images = load_images(args.data)
    eval_images = load_images(args.eval_data) if args.eval_data else None
    print(f"pirqa train: {len(images)} images, method {method}, {args.config} generator, "
          f"up to step {args.steps}", file=sys.stderr)

    def log(record: dict) -> None:
        print(json.dumps({k: round(v, 6) if isinstance(v, float) else v
                          for k, v in record.items()}), flush=True)

    result = train(config, images, checkpoint_io=store, resume=args.resume is not None,
                   log=log, eval_images=eval_images, init_from=args.init_from)
    where = f"resumed at step {result.resumed_from}, " if result.resumed_from else ""
    print(f"pirqa train: {where}reached step {result.step}; checkpoints in {args.out}",
          file=sys.stderr)
    return 0
