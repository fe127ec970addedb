"""Progress on a terminal for long steps; silent when stderr is not a terminal."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager


@contextmanager
def step(label: str, *, enabled: bool | None = None):
    """Print ``label ...`` and, when the block ends, its duration."""
    enabled = sys.stderr.isatty() if enabled is None else enabled
    t0 = time.perf_counter()
    if enabled:
        print(f"{label} ...", end="", file=sys.stderr, flush=True)
    try:
        yield
    finally:
        if enabled:
            print(f" {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
