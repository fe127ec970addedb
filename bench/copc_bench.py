"""A survey of many structures: ``pirqa index`` beside a laspy chunked copy, and one
structure read by its bounds out of the COPC survey beside reading a file that holds only
that structure. Every step runs in a fresh process (its peak memory is its own: VmHWM).

The site is ``--structures`` synthetic buildings of ``--points`` points each in a row, 40 m
apart, written as one LAZ; the single structure's own file is the first building alone.

Usage: python bench/copc_bench.py [--structures 4] [--points 2000000] [--repeats 3]
                                  [--workdir DIR] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PEAK = """
def _peak_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
"""

_INDEX = _PEAK + r"""
import sys, time, json
from pirqa.io.copc import index_copc
t = time.perf_counter()
report = index_copc(sys.argv[1], sys.argv[2])
print(json.dumps({"seconds": time.perf_counter() - t, "peak_mb": _peak_mb(), **report}))
"""

_COPY = _PEAK + r"""
import sys, time, json
import laspy
t = time.perf_counter()
with laspy.open(sys.argv[1], laz_backend=laspy.LazBackend.LazrsParallel) as src:
    with laspy.open(sys.argv[2], mode="w", header=src.header, do_compress=True,
                    laz_backend=laspy.LazBackend.LazrsParallel) as dst:
        for chunk in src.chunk_iterator(2_000_000):
            dst.write_points(chunk)
print(json.dumps({"seconds": time.perf_counter() - t, "peak_mb": _peak_mb()}))
"""

_READ = _PEAK + r"""
import sys, time, json
from pirqa.io import read_cloud
t = time.perf_counter()
bounds = json.loads(sys.argv[2]) if len(sys.argv) > 2 else None
cloud = read_cloud(sys.argv[1], bounds=bounds)
print(json.dumps({"seconds": time.perf_counter() - t, "points": len(cloud),
                  "peak_mb": _peak_mb()}))
"""


def _run(code: str, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "shared"), str(ROOT)])}
    done = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def prepare(work: Path, structures: int, points: int) -> dict:
    sys.path[:0] = [str(ROOT / "shared"), str(ROOT)]
    import numpy as np

    from pirqa.cloud import PointCloud
    from pirqa.io import write_cloud
    from pirqa.mcop.footprint import footprint_bounds, parse_footprint
    from pirqa.synth import make_structure

    site, one = work / "site.laz", work / "structure.laz"
    meta = work / "site.json"
    if site.is_file() and one.is_file() and meta.is_file():
        return json.loads(meta.read_text())
    t = time.perf_counter()
    sample = make_structure("building", seed=7, n_points=points)
    world = sample.truth.world()
    step = world[:, 0].max() - world[:, 0].min() + 40.0
    write_cloud(one, sample.truth)
    clouds = [world + [i * step, 0.0, 0.0] for i in range(structures)]
    survey = PointCloud.from_world(np.concatenate(clouds),
                                   colors=np.concatenate([sample.truth.colors] * structures),
                                   crs=sample.truth.crs)
    write_cloud(site, survey)
    fp = parse_footprint(sample.footprint)
    info = {"site_points": len(survey), "structure_points": len(sample.truth),
            "bounds": footprint_bounds(fp, 1.5), "prepare_s": time.perf_counter() - t}
    meta.write_text(json.dumps(info))
    return info


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--structures", type=int, default=4)
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    tmp = tempfile.TemporaryDirectory() if args.workdir is None else None
    work = Path(tmp.name) if tmp else args.workdir
    work.mkdir(parents=True, exist_ok=True)
    results: dict = {"prepare": prepare(work, args.structures, args.points)}
    site, copc = str(work / "site.laz"), str(work / "site.copc.laz")
    results["index"] = _run(_INDEX, site, copc)
    results["laspy_copy"] = _run(_COPY, site, str(work / "copy.laz"))
    bounds = json.dumps(results["prepare"]["bounds"])
    rows: dict[str, list] = {"copc_bounds": [], "structure_file": []}
    for _ in range(args.repeats):
        rows["copc_bounds"].append(_run(_READ, copc, bounds))
        rows["structure_file"].append(_run(_READ, str(work / "structure.laz")))
    for key, runs in rows.items():
        results[key] = {"median_s": statistics.median(r["seconds"] for r in runs),
                        "points": runs[0]["points"],
                        "peak_mb": max(r["peak_mb"] for r in runs),
                        "runs_s": [r["seconds"] for r in runs]}
    results["ratio_copc_read_vs_structure_file"] = (results["copc_bounds"]["median_s"]
                                                    / results["structure_file"]["median_s"])
    results["ratio_index_vs_laspy_copy"] = (results["index"]["seconds"]
                                            / results["laspy_copy"]["seconds"])
    results["load_average"] = os.getloadavg()
    results["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if tmp:
        tmp.cleanup()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
