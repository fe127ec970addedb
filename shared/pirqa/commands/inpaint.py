"""``pirqa inpaint``: complete the missing pixels of one MCOP file with a trained model."""

from __future__ import annotations

import dataclasses
import sys
import time


def register(sub) -> None:
    p = sub.add_parser("inpaint", help="fill the missing pixels of an MCOP file with a model")
    p.add_argument("mcop", help="MCOP file (.npz)")
    p.add_argument("--model", required=True,
                   help="generator checkpoint (generator.pt or a training last.pt)")
    p.add_argument("--out", required=True, help="completed MCOP file (.npz)")
    p.add_argument("--tile", type=int, default=1024,
                   help="columns per tile, bounding memory (0: the whole image at once)")
    p.add_argument("--device", default=None, help="cpu, cuda, ... (default: cpu)")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from pirqa.mcop import load_mcop, save_mcop
    from pirqa.model import inpaint, load_generator

    image = load_mcop(args.mcop)
    generator = load_generator(args.model, map_location=args.device or "cpu")
    t = time.perf_counter()
    channels = inpaint(generator, image.channels, image.mask, tile=args.tile or None,
                       device=args.device)
    seconds = time.perf_counter() - t
    # every pixel now has a value; what was observed is recorded in the metadata
    meta = {**image.meta, "inpainted": {"model": str(args.model),
                                        "observed_fraction": float(image.mask.mean()),
                                        "generator": dataclasses.asdict(generator.config)}}
    done = image.with_channels(channels, mask=np.ones_like(image.mask))
    save_mcop(args.out, dataclasses.replace(done, meta=meta))
    print(f"pirqa inpaint: {image.height} x {image.width}, {(~image.mask).sum()} pixels filled "
          f"in {seconds:.1f} s -> {args.out}", file=sys.stderr)
    return 0
