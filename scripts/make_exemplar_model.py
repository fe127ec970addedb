"""Derive ``pirqa-tiny-patchmatch.pt`` (the exemplar-fill model) from the shipped tiny model.

    python scripts/make_exemplar_model.py

The ``tiny-patchmatch`` generator has the shipped ``tiny`` network's layers; only what its
fill input means differs (PatchMatch colour instead of the smooth colour fill; Telea depth in
both). The derived file keeps every trained weight, so the depth residual is the shipped
model's, and zeroes the colour rows of the residual head, so before any site adaptation its
colour is exactly the PatchMatch fill; the site adaptation then learns a low-pass colour shift
(``colour_lowpass``) and the depth residual. Measured in BENCHMARKS.md ("An exemplar fill as
the base").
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


def derive() -> Generator:
    shipped = load_generator(MODELS / "pirqa-tiny-synth.pt")
    exemplar = Generator(GeneratorConfig.named("tiny-patchmatch"))
    exemplar.load_state_dict(shipped.state_dict())
    with torch.no_grad():
        exemplar.head.weight[:3].zero_()
        exemplar.head.bias[:3].zero_()
    return exemplar.eval()


def main() -> int:
    out = MODELS / "pirqa-tiny-patchmatch.pt"
    out.write_bytes(save_generator(derive()))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
