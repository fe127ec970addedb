"""MCOP core benchmark: read, project and reproject a 15-million-point synthetic building,
beside Open3D's tensor-API pinhole projection of the same points into an image of the same
pixel count, timed in the same run.

Each stage runs in its own child process so that its peak memory (ru_maxrss) is its own.
Usage: python bench/mcop_bench.py [--points 15000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    """This process's peak resident memory (VmHWM: reset at exec, unlike ru_maxrss)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _stage(name: str, workdir: str, repeats: int, queue) -> None:
    import numpy as np

    from pirqa.io import read_cloud
    from pirqa.mcop import load_footprint, load_mcop, project_cloud, reproject

    work = Path(workdir)
    base = _rss_mb()
    times = []
    info: dict = {}
    if name == "read":
        for _ in range(repeats):
            t = time.perf_counter()
            cloud = read_cloud(work / "building.ply")
            times.append(time.perf_counter() - t)
            info["points"] = len(cloud)
            del cloud
    elif name in ("project", "open3d"):
        xyz = np.load(work / "xyz.npy")
        colors = np.load(work / "colors.npy")
        origin = np.load(work / "origin.npy")
        info["input_mb"] = (xyz.nbytes + colors.nbytes) / 2**20
        base = _rss_mb()
        if name == "project":
            from pirqa.cloud import PointCloud

            cloud = PointCloud(xyz=xyz, origin=origin, colors=colors)
            fp = load_footprint(work / "footprint.geojson")
            project_cloud(cloud, fp)  # warm-up: Numba compile (cached on disk afterwards)
            base_peak = _peak_mb()
            for _ in range(repeats):
                t = time.perf_counter()
                image = project_cloud(cloud, fp)
                times.append(time.perf_counter() - t)
            info["shape"] = list(image.channels.shape[1:])
            info["observed_pixels"] = int(image.mask.sum())
            from pirqa.mcop import save_mcop

            save_mcop(work / "building.npz", image)
            info["warm_peak_mb"] = base_peak
        else:
            import open3d as o3d

            shape = json.loads((work / "shape.json").read_text())
            h, w = shape
            dev = o3d.core.Device("CPU:0")
            pts = o3d.t.geometry.PointCloud(dev)
            centre = xyz.mean(axis=0)
            # a camera 30 m back from the building, looking at it, so every point projects
            cam_xyz = (xyz - centre + np.array([0, 0, 30.0], dtype=np.float32)).astype(
                np.float32)
            pts.point.positions = o3d.core.Tensor(cam_xyz, o3d.core.float32, dev)
            f = 0.5 * w / np.tan(np.radians(30))
            intr = o3d.core.Tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]],
                                   o3d.core.float64)
            extr = o3d.core.Tensor(np.eye(4), o3d.core.float64)
            for _ in range(repeats + 1):
                t = time.perf_counter()
                img = pts.project_to_depth_image(w, h, intr, extr, depth_scale=1.0,
                                                 depth_max=100.0)
                times.append(time.perf_counter() - t)
            times = times[1:]
            info["shape"] = [h, w]
            info["nonzero_pixels"] = int((np.asarray(img.as_tensor().numpy()) > 0).sum())
    elif name == "reproject":
        image = load_mcop(work / "building.npz")
        base = _rss_mb()
        for _ in range(repeats):
            t = time.perf_counter()
            out = reproject(image)
            times.append(time.perf_counter() - t)
        info["points_out"] = len(out)
    info.update(stage=name, median_s=statistics.median(times), times_s=times,
                peak_mb=_peak_mb(), base_mb=base)
    queue.put(info)


def run_stage(name: str, workdir: str, repeats: int) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_stage, args=(name, workdir, repeats, q))
    p.start()
    res = q.get()
    p.join()
    return res


def prepare(workdir: Path, points: int) -> dict:
    import numpy as np

    from pirqa.io import write_cloud
    from pirqa.synth import make_structure

    t = time.perf_counter()
    sample = make_structure("building", seed=7, n_points=points)
    gen = time.perf_counter() - t
    cloud = sample.truth if len(sample.truth) >= 0.9 * points else sample.input
    write_cloud(workdir / "building.ply", cloud)
    np.save(workdir / "xyz.npy", cloud.xyz)
    np.save(workdir / "colors.npy", cloud.colors)
    np.save(workdir / "origin.npy", cloud.origin)
    (workdir / "footprint.geojson").write_text(json.dumps(sample.footprint))
    return {"points": len(cloud), "generate_s": gen}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=15_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        prep = prepare(work, args.points)
        results = {"prepare": prep}
        for stage in ("read", "project"):
            results[stage] = run_stage(stage, tmp, args.repeats)
        (work / "shape.json").write_text(json.dumps(results["project"]["shape"]))
        results["open3d"] = run_stage("open3d", tmp, args.repeats)
        results["reproject"] = run_stage("reproject", tmp, args.repeats)
    pr, o3 = results["project"], results["open3d"]
    results["ratio_project_vs_open3d"] = pr["median_s"] / o3["median_s"]
    # peak of the projecting process (interpreter, libraries and the input arrays included),
    # and the part above what it held before projecting, both over the input arrays' size
    results["project_peak_over_input"] = pr["peak_mb"] / pr["input_mb"]
    results["project_added_peak_over_input"] = (pr["peak_mb"] - pr["base_mb"]) / pr["input_mb"]
    results["machine"] = f"{platform.node()} {platform.machine()} {os.cpu_count()} cores"
    results["python"] = sys.version.split()[0]
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
