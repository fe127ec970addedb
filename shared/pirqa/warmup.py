"""Compile every Numba kernel into the on-disk cache before the first job needs it.

A fresh process that finds no cached machine code compiles Pirqa's kernels on first use: about
17 s of CPU on an idle 2-core machine, and a minute and more on a busy one (issue 13, item 4).
:func:`compile_kernels` runs the commands a worker runs (``synth``, ``project`` of PLY, LAS
and COPC input, ``preview``, ``reproject``) on small structures in a temporary folder, so that
each kernel is compiled for the argument types real inputs give it and written to Numba's
cache; every later process loads the machine code instead (well under a second).

Where the cache lives: ``NUMBA_CACHE_DIR`` when set (the images set it to a folder their
unprivileged user owns, filled at build time), else beside the kernels' modules. Numba keys
each cached kernel by the CPU it was compiled for; an image built with ``NUMBA_CPU_NAME=generic``
carries code that every x86-64 host can load (the cost, measured in ``BENCHMARKS.md``: SIMD
limited to the baseline instruction set).

``pirqa warmup`` is the command; the Dockerfile runs it while building, and
``scripts/install.sh`` after installing.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# the commands whose kernels a worker uses, as a user runs them; {d} is the work folder
_COMMANDS = (
    "synth --kind wall --seed 1 --points 6000 --out-dir {d}/wall",
    "synth --kind tower --seed 2 --points 6000 --out-dir {d}/tower",
    "project {d}/wall/input.ply --footprint {d}/wall/footprint.geojson --out {d}/wall.npz "
    "--previews {d}/previews",
    "project {d}/tower/input.ply --footprint {d}/tower/footprint.geojson --out {d}/tower.npz",
    "reproject {d}/wall.npz --out {d}/wall.las",
    "reproject {d}/tower.npz --out {d}/tower.ply",
    "project {d}/wall.las --footprint {d}/wall/footprint.geojson --out {d}/wall-las.npz",
    "index {d}/wall.las --out {d}/wall.copc.laz",
    "project {d}/wall.copc.laz --footprint {d}/wall/footprint.geojson --out {d}/wall-copc.npz",
    # a footprint without ground_z or expected_height_m: both estimated from the points
    "project {d}/tower/input.ply --footprint {d}/bare.geojson --out {d}/tower-bare.npz",
)


def cache_dir() -> str:
    """Where this process's Numba cache is (``NUMBA_CACHE_DIR`` or beside the modules)."""
    return os.environ.get("NUMBA_CACHE_DIR") or "beside the modules (__pycache__)"


def _dispatchers() -> list[Any]:
    from numba.core.registry import CPUDispatcher

    from pirqa.io import _kernels as io_kernels
    from pirqa.mcop import _kernels as mcop_kernels

    return [obj for module in (io_kernels, mcop_kernels) for obj in vars(module).values()
            if isinstance(obj, CPUDispatcher)]


def compile_kernels(main: Callable[[list[str]], int]) -> dict[str, Any]:
    """Run the worker's commands on small inputs through ``main`` (``pirqa.cli.main``,
    handed in: the library does not import the command line); how many kernels compiled
    or loaded."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pirqa-warmup-") as d:
        for line in _COMMANDS:
            if "bare.geojson" in line:
                _bare_footprint(Path(d, "tower", "footprint.geojson"), Path(d, "bare.geojson"))
            argv = line.format(d=d).split()
            with contextlib.redirect_stdout(io.StringIO()):
                code = main(argv)
            if code:
                raise RuntimeError(f"pirqa warmup: `pirqa {' '.join(argv)}` exited {code}")
    import numpy as np

    from pirqa.mcop import _kernels

    # the check a cloud with NaN or infinite coordinates meets (the commands above have none)
    _kernels.count_nonfinite(np.zeros((4, 3), dtype=np.float32))
    dispatchers = _dispatchers()
    compiled = loaded = 0
    for dispatcher in dispatchers:
        compiled += sum(dispatcher.stats.cache_misses.values())
        loaded += sum(dispatcher.stats.cache_hits.values())
    return {"seconds": time.perf_counter() - t0, "compiled": compiled, "loaded": loaded,
            "kernels": len(dispatchers), "cache": cache_dir(),
            "cpu": os.environ.get("NUMBA_CPU_NAME") or "host"}


def _bare_footprint(source: Path, target: Path) -> None:
    import json

    doc = json.loads(source.read_text())
    for feature in doc.get("features", []):
        feature["properties"] = {}
    target.write_text(json.dumps(doc))


def main_report(report: dict[str, Any]) -> str:
    return (f"pirqa warmup: {report['compiled']} kernel signatures compiled, "
            f"{report['loaded']} loaded from the cache, in {report['seconds']:.1f} s "
            f"(cache: {report['cache']}; CPU: {report['cpu']})")


def cache_files(root: str | os.PathLike) -> dict[str, float]:
    """Every cache file under ``root`` with its modification time (what a compile changes)."""
    return {str(p): p.stat().st_mtime for p in Path(root).rglob("*")
            if p.suffix in (".nbi", ".nbc")}
