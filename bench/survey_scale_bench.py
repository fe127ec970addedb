"""A survey at scale, whole commands as a user runs them, each in a fresh process timed and
measured from outside (``/usr/bin/time -v``: wall clock and peak resident memory):

- ``pirqa index SITE.laz`` beside a laspy chunked copy of the same file (the PDAL-free floor:
  parallel lazrs decoding and encoding, 2 M points a chunk);
- one structure read out of the COPC site by its footprint's bounds beside reading a LAZ file
  that holds only that structure (``read_cloud`` alone, and ``pirqa project`` whole), in
  alternating pairs.

The site is ``--structures`` copies of one synthetic building of ``--points`` points on a
square grid (the building's extent plus 20 m apart), written to one LAZ copy by copy
(streamed: the generator holds one building, not the site); the structure's own file is the
first building alone, whose points the site holds unchanged.

Usage: python bench/survey_scale_bench.py --structures 10 [--points 2000000] [--repeats 3]
                                          --workdir DIR [--json OUT] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "shared"), str(ROOT)])}

_COPY = r"""
import sys
import laspy
with laspy.open(sys.argv[1], laz_backend=laspy.LazBackend.LazrsParallel) as src:
    with laspy.open(sys.argv[2], mode="w", header=src.header, do_compress=True,
                    laz_backend=laspy.LazBackend.LazrsParallel) as dst:
        for chunk in src.chunk_iterator(2_000_000):
            dst.write_points(chunk)
"""

_READ = r"""
import sys, json
from pirqa.io import read_cloud
bounds = json.loads(sys.argv[2]) if len(sys.argv) > 2 else None
cloud = read_cloud(sys.argv[1], bounds=bounds)
print(json.dumps({"points": len(cloud)}))
"""


def timed(*argv: str) -> dict:
    """Run ``argv`` in a fresh process under /usr/bin/time -v: wall seconds, peak MiB, stdout."""
    done = subprocess.run(["/usr/bin/time", "-v", *argv], env=ENV, capture_output=True,
                          text=True, check=False, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"{argv}: {done.stderr[-3000:]}")
    peak = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", done.stderr)[1])
    clock = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)",
                      done.stderr)[1].split(":")
    seconds = sum(float(v) * 60 ** i for i, v in enumerate(reversed(clock)))
    return {"seconds": seconds, "peak_mb": peak / 1024, "stdout": done.stdout.strip()[-500:]}


def prepare(work: Path, structures: int, points: int) -> dict:
    """site.laz (``structures`` copies of one building on a grid), structure.laz (the first
    alone) and its footprint; reused when already there."""
    meta = work / "site.json"
    if meta.is_file():
        return json.loads(meta.read_text())
    sys.path[:0] = [str(ROOT / "shared"), str(ROOT)]
    import math

    import laspy
    import numpy as np

    from pirqa.io import write_cloud
    from pirqa.mcop.footprint import footprint_bounds, parse_footprint
    from pirqa.synth import make_structure

    t = time.perf_counter()
    sample = make_structure("building", seed=7, n_points=points)
    one = work / "structure.laz"
    write_cloud(one, sample.truth)
    (work / "footprint.geojson").write_text(json.dumps(sample.footprint, default=float))
    las = laspy.read(one)
    hdr = las.header
    span = np.ptp(np.asarray(las.x)), np.ptp(np.asarray(las.y))
    step = float(max(span)) + 20.0
    side = math.ceil(math.sqrt(structures))
    header = laspy.LasHeader(point_format=hdr.point_format, version=hdr.version)
    header.scales, header.offsets = hdr.scales, hdr.offsets
    for vlr in hdr.vlrs:
        header.vlrs.append(vlr)
    raw_x, raw_y = np.asarray(las.X).copy(), np.asarray(las.Y).copy()
    with laspy.open(work / "site.laz", mode="w", header=header, do_compress=True,
                    laz_backend=laspy.LazBackend.LazrsParallel) as out:
        for i in range(structures):
            las.X = raw_x + round(step * (i % side) / hdr.scales[0])
            las.Y = raw_y + round(step * (i // side) / hdr.scales[1])
            out.write_points(las.points)
    info = {"site_points": structures * len(las.points), "structure_points": len(las.points),
            "structures": structures, "grid_step_m": step,
            "bounds": footprint_bounds(parse_footprint(sample.footprint), 1.5),
            "site_bytes": (work / "site.laz").stat().st_size, "structure_bytes":
            one.stat().st_size, "prepare_s": time.perf_counter() - t}
    meta.write_text(json.dumps(info))
    return info


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--structures", type=int, required=True)
    ap.add_argument("--points", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--skip-copy", action="store_true", help="no laspy copy (already timed)")
    args = ap.parse_args(argv)
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                     "load_before": os.getloadavg()}
    results["prepare"] = prepare(work, args.structures, args.points)
    print(json.dumps(results["prepare"]), flush=True)
    site, copc = work / "site.laz", work / "site.copc.laz"
    copc.unlink(missing_ok=True)
    results["index"] = timed(py, "-m", "pirqa.cli", "index", str(site), "--out", str(copc))
    results["index"]["copc_bytes"] = copc.stat().st_size
    print("index", json.dumps(results["index"]), flush=True)
    if not args.skip_copy:
        results["laspy_copy"] = timed(py, "-c", _COPY, str(site), str(work / "copy.laz"))
        (work / "copy.laz").unlink(missing_ok=True)
        print("copy", json.dumps(results["laspy_copy"]), flush=True)
    bounds = json.dumps(results["prepare"]["bounds"])
    one, fp = work / "structure.laz", work / "footprint.geojson"
    runs: dict[str, list] = {k: [] for k in ("read_copc", "read_file", "project_copc",
                                             "project_file")}
    for _ in range(args.repeats):  # alternating pairs
        runs["read_copc"].append(timed(py, "-c", _READ, str(copc), bounds))
        runs["read_file"].append(timed(py, "-c", _READ, str(one)))
        runs["project_copc"].append(timed(py, "-m", "pirqa.cli", "project", str(copc),
                                          "--footprint", str(fp), "--out",
                                          str(work / "a.npz")))
        runs["project_file"].append(timed(py, "-m", "pirqa.cli", "project", str(one),
                                          "--footprint", str(fp), "--out",
                                          str(work / "b.npz")))
        print({k: round(v[-1]["seconds"], 2) for k, v in runs.items()}, flush=True)
    for key, rows in runs.items():
        results[key] = {"median_s": statistics.median(r["seconds"] for r in rows),
                        "runs_s": [r["seconds"] for r in rows],
                        "peak_mb": max(r["peak_mb"] for r in rows),
                        "stdout": rows[0]["stdout"]}
    results["ratio_read"] = results["read_copc"]["median_s"] / results["read_file"]["median_s"]
    results["ratio_project"] = (results["project_copc"]["median_s"]
                                / results["project_file"]["median_s"])
    if "laspy_copy" in results:
        results["ratio_index_vs_copy"] = (results["index"]["seconds"]
                                          / results["laspy_copy"]["seconds"])
    results["load_after"] = os.getloadavg()
    text = json.dumps(results, indent=2)
    if args.json:
        args.json.write_text(text)
    print(text)
    return results


if __name__ == "__main__":
    main()
