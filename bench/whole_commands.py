"""Whole commands as users run them, each in a fresh process, beside Open3D in the same run.

- ``pirqa --help`` and ``pirqa project --help``: the cost of starting the CLI, beside
  ``python -c pass`` (the interpreter's own start, the floor).
- ``pirqa project``: a 15 M-point building in a binary PLY with double (survey)
  coordinates -> an MCOP file, the whole command (interpreter, imports, Numba's cached
  kernels, read, crop, projection, write).
- Open3D, the same file: ``o3d.t.io.read_point_cloud`` + ``project_to_depth_image`` into a
  depth image of the MCOP image's pixel count (a camera 30 m in front of the long side, the
  intrinsics fitted to the bounding box), in its own fresh process.
- ``stages``: one fresh process that runs what ``pirqa project`` runs, with a clock on each
  step (imports, read, crop, project, write): where the whole command's time goes.

The two whole commands alternate, repeat after repeat, so that they share the machine's
load; the report gives medians and the median of the per-repeat ratios. Run it with
``OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1`` to hold both to one thread each (Open3D uses
OpenMP, Pirqa's kernels Numba's pool); the report records the setting. The big file is
generated in ``--workdir`` (default: a temporary folder) and never kept in the repository.

Usage: python bench/whole_commands.py [--points 15000000] [--repeats 3] [--workdir DIR]
                                      [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_OPEN3D = r"""
import sys, time, json
t0 = time.perf_counter()
import numpy as np
import open3d as o3d
path, h, w = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
t1 = time.perf_counter()
pcd = o3d.t.io.read_point_cloud(path)
t2 = time.perf_counter()
lo = pcd.point.positions.min(0).numpy()
hi = pcd.point.positions.max(0).numpy()
c, ext = (lo + hi) / 2, hi - lo
# the projection takes float32 positions: survey coordinates are centred first, in float64
pcd.point.positions = (pcd.point.positions - o3d.core.Tensor(c)).to(o3d.core.float32)
along, across = (0, 1) if ext[0] >= ext[1] else (1, 0)
pose = np.zeros((4, 4))  # camera x = along the wall, y = down, z = across + 30 m
pose[0, along], pose[1, 2], pose[2, across], pose[3, 3] = 1.0, -1.0, 1.0, 1.0
pose[:3, 3] = [0.0, 0.0, 30.0]
near = 30.0 - ext[across] / 2
k = np.array([[(w - 1) * near / ext[along], 0, (w - 1) / 2],
              [0, (h - 1) * near / ext[2], (h - 1) / 2], [0, 0, 1]])
img = pcd.project_to_depth_image(w, h, o3d.core.Tensor(k), o3d.core.Tensor(pose),
                                 depth_scale=1.0, depth_max=100.0)
t3 = time.perf_counter()
filled = int((img.as_tensor().numpy() > 0).sum())
print(json.dumps({"import_s": t1 - t0, "read_s": t2 - t1, "project_s": t3 - t2,
                  "filled_pixels": filled}))
"""

_STAGES = r"""
import sys, time, json
t0 = time.perf_counter()
from pirqa.io import read_cloud
from pirqa.mcop import crop_to_footprint, load_footprint, project_cloud, save_mcop
from pirqa.mcop.project import parse_guide
t1 = time.perf_counter()
fp = load_footprint(sys.argv[2])
cloud = read_cloud(sys.argv[1])
t2 = time.perf_counter()
cloud = crop_to_footprint(cloud, fp, buffer_m=1.5)
t3 = time.perf_counter()
image = project_cloud(cloud, fp, pixel_size=0.02, guide=parse_guide(None))
t4 = time.perf_counter()
save_mcop(sys.argv[3], image)
t5 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "read_s": t2 - t1, "crop_s": t3 - t2,
                  "project_s": t4 - t3, "write_s": t5 - t4, "shape": [image.height, image.width],
                  "observed": float(image.mask.mean()), "points": len(cloud)}))
"""


def _env() -> dict:
    path = os.pathsep.join([str(ROOT / "shared"), str(ROOT)])
    return {**os.environ, "PYTHONPATH": path}


def _timed(argv: list[str]) -> tuple[float, str]:
    t = time.perf_counter()
    done = subprocess.run(argv, env=_env(), capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t
    if done.returncode != 0:
        raise RuntimeError(f"{argv[:3]} failed ({done.returncode}): {done.stderr[-2000:]}")
    return seconds, done.stdout


def _pirqa(*args: str) -> list[str]:
    return [sys.executable, "-m", "pirqa.cli", *args]


def prepare(work: Path, points: int) -> dict:
    """A synthetic building at its survey (UTM) coordinates, written as double PLY."""
    out = work / f"building-{points}.ply"
    fp = work / "footprint.geojson"
    if out.is_file() and fp.is_file():
        return {"points": points, "generate_s": 0.0, "reused": True}
    sys.path[:0] = [str(ROOT / "shared"), str(ROOT)]
    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    t = time.perf_counter()
    sample = make_structure("building", seed=7, n_points=points)
    write_cloud(out, sample.truth)
    fp.write_text(json.dumps(sample.footprint))
    return {"points": len(sample.truth), "generate_s": time.perf_counter() - t,
            "origin": sample.truth.origin.tolist()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=15_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory()
        work = Path(tmp.name)
    else:
        work = args.workdir
        work.mkdir(parents=True, exist_ok=True)
    results: dict = {"prepare": prepare(work, args.points)}
    ply, fp, out = (str(work / f"building-{args.points}.ply"), str(work / "footprint.geojson"),
                    str(work / "building.npz"))
    results["file_mb"] = Path(ply).stat().st_size / 2**20
    project = _pirqa("project", ply, "--footprint", fp, "--out", out)
    # warm-up: Numba's cache is built on the first run, the page cache holds the file
    _, stdout = _timed(project)
    shape = [int(v) for v in stdout.split(":")[1].split("MCOP")[0].split("x")]
    results["mcop_shape"] = shape
    _timed([sys.executable, "-c", _OPEN3D, ply, str(shape[0]), str(shape[1])])
    rows: dict[str, list] = {k: [] for k in ("python", "help", "project_help", "pirqa_project",
                                             "open3d", "open3d_detail", "stages")}
    for _ in range(args.repeats):
        rows["python"].append(_timed([sys.executable, "-c", "pass"])[0])  # the floor
        rows["help"].append(_timed(_pirqa("--help"))[0])
        rows["project_help"].append(_timed(_pirqa("project", "--help"))[0])
        rows["pirqa_project"].append(_timed(project)[0])
        seconds, stdout = _timed([sys.executable, "-c", _OPEN3D, ply, str(shape[0]),
                                  str(shape[1])])
        rows["open3d"].append(seconds)
        rows["open3d_detail"].append(json.loads(stdout.strip().splitlines()[-1]))
        rows["stages"].append(json.loads(_timed([sys.executable, "-c", _STAGES, ply, fp,
                                                 out])[1].strip().splitlines()[-1]))
    for key in ("python", "help", "project_help", "pirqa_project", "open3d"):
        results[key] = {"median_s": statistics.median(rows[key]), "runs_s": rows[key]}
    ratios = [a / b for a, b in zip(rows["pirqa_project"], rows["open3d"], strict=True)]
    results["ratio_project_vs_open3d"] = {
        "of_medians": results["pirqa_project"]["median_s"] / results["open3d"]["median_s"],
        "median_of_pairs": statistics.median(ratios), "pairs": ratios}
    for key in ("stages", "open3d_detail"):
        results[key] = {name: statistics.median(r[name] for r in rows[key])
                        for name in rows[key][0] if name.endswith("_s")}
    results["stages"]["observed"] = rows["stages"][0]["observed"]
    results["open3d_detail"]["filled_pixels"] = rows["open3d_detail"][0]["filled_pixels"]
    results["machine"] = f"{platform.node()} {platform.machine()} {os.cpu_count()} cores"
    results["load_average"] = os.getloadavg()
    results["threads"] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    results["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if tmp is not None:
        tmp.cleanup()
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
