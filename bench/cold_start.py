"""A fresh worker's first job with and without the Numba cache (issue 13, item 4).

Each figure is a whole command in a fresh process, as a worker's first job meets it:

* ``pirqa project`` of one structure with an empty cache folder (every kernel compiled in the
  job) against the same command after ``pirqa warmup`` filled the folder (kernels loaded);
* ``pirqa warmup`` itself, cold (what an image build or an install pays once) and warm;
* both for the host's CPU and for ``NUMBA_CPU_NAME=generic`` (the code the images carry, which
  any x86-64 host loads), so the price of generic code shows in the warm project times.

    python bench/cold_start.py [--points 2000000] [--repeats 3] [--json out.json]

Commands alternate repeat after repeat; medians are reported with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(env: dict[str, str], *args: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pirqa.cli", *args], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, timeout=1800)
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    base = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])}
    base.pop("NUMBA_CPU_NAME", None)
    work = Path(tempfile.mkdtemp(prefix="pirqa-cold-"))
    try:
        _run(base, "synth", "--kind", "building", "--seed", "7", "--points", str(args.points),
             "--out-dir", str(work / "s"))
        project = ("project", str(work / "s" / "input.ply"), "--footprint",
                   str(work / "s" / "footprint.geojson"), "--out", str(work / "out.npz"))
        times: dict[str, list[float]] = {}
        load = [os.getloadavg()[0]]
        for r in range(args.repeats):
            for cpu in ("host", "generic"):
                env = {**base, "NUMBA_CACHE_DIR": str(work / f"cache-{cpu}-{r}")}
                if cpu == "generic":
                    env["NUMBA_CPU_NAME"] = "generic"
                times.setdefault(f"{cpu}: project, empty cache", []).append(_run(env, *project))
                shutil.rmtree(env["NUMBA_CACHE_DIR"])
                times.setdefault(f"{cpu}: warmup, empty cache", []).append(_run(env, "warmup"))
                times.setdefault(f"{cpu}: warmup, filled", []).append(_run(env, "warmup"))
                times.setdefault(f"{cpu}: project, after warmup", []).append(
                    _run(env, *project))
            load.append(os.getloadavg()[0])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    medians = {k: statistics.median(v) for k, v in times.items()}
    report = {"points": args.points, "repeats": args.repeats, "runs": times,
              "medians": medians, "load_1min": load,
              "first_job_speedup": {cpu: medians[f"{cpu}: project, empty cache"]
                                    / medians[f"{cpu}: project, after warmup"]
                                    for cpu in ("host", "generic")},
              "generic_vs_host_warm": medians["generic: project, after warmup"]
              / medians["host: project, after warmup"]}
    lines = ["| command (fresh process) | median s | runs |", "|---|---:|---|"]
    for k, v in times.items():
        lines.append(f"| {k} | {medians[k]:.1f} | {', '.join(f'{x:.1f}' for x in v)} |")
    print("\n".join(lines))
    print(json.dumps({k: report[k] for k in ("first_job_speedup", "generic_vs_host_warm",
                                             "load_1min")}, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
    sys.exit(0)
