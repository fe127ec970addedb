"""Derive the exemplar-fill models from the shipped tiny model.

    python scripts/make_exemplar_model.py

writes ``pirqa-tiny-patchmatch.pt`` and ``pirqa-tiny-course.pt``. Their generators have the
shipped ``tiny`` network's layers; only what the fill input means differs (PatchMatch colour,
or course quilting's observed pixels of the same rows, instead of the smooth colour fill;
Telea depth in all). The derived files keep every trained weight, so the depth residual is
the shipped model's, and zero the colour rows of the residual head, so before any site
adaptation their colour is exactly the exemplar fill. The site adaptation then learns the
depth residual, and for ``tiny-patchmatch`` a low-pass colour shift (``colour_lowpass``);
``tiny-course`` has no colour residual (its colour stays the quilt's). Measured in
BENCHMARKS.md ("An exemplar fill as the base", "Course quilting").
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "shared"))

from pirqa.model import (  # noqa: E402
    Generator,
    GeneratorConfig,
    load_generator,
    save_generator,
)

MODELS = ROOT / "shared" / "pirqa" / "models"


EXEMPLAR_CONFIGS = ("tiny-patchmatch", "tiny-course")


def derive(config: str = "tiny-patchmatch") -> Generator:
    shipped = load_generator(MODELS / "pirqa-tiny-synth.pt")
    exemplar = Generator(GeneratorConfig.named(config))
    exemplar.load_state_dict(shipped.state_dict())
    with torch.no_grad():
        exemplar.head.weight[:3].zero_()
        exemplar.head.bias[:3].zero_()
    return exemplar.eval()


def main() -> int:
    for config in EXEMPLAR_CONFIGS:
        out = MODELS / f"pirqa-{config}.pt"
        out.write_bytes(save_generator(derive(config)))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
