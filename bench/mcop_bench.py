"""MCOP core benchmark: read, project and reproject a 15-million-point synthetic building,
beside Open3D's tensor-API pinhole projection of the same points into an image of the same
pixel count, timed in the same run.

Open3D is timed three ways, each in its own process:
- ``all_in_view``: a camera 30 m in front of the building's long side, its intrinsics fitted
  so that every point falls inside the 384 x 7622 image and the building fills it (fx != fy:
  the image is 20 times wider than high). Every point is projected and z-buffered, as in
  the MCOP projection: this is the like-for-like baseline.
- ``all_in_view_1cpu``: the same, the process pinned to one CPU. Open3D's parallel
  projection contends on this machine (several times slower on two cores than on one), so
  its fastest configuration is the one the target is held to.
- ``culled``: the first sessions' camera (60 degrees wide, 30 m above the building), which
  sees only a few percent of the points and discards the rest before any z-buffering;
  kept for comparison with the earlier figures.

``project_1cpu`` repeats the projection pinned to one CPU with one Numba thread, beside
``all_in_view_1cpu``.

Each stage runs in its own child process so that its peak memory (VmHWM) is its own.
Usage: python bench/mcop_bench.py [--points 15000000] [--repeats 5]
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
    elif name.startswith(("project", "open3d")):
        xyz = np.load(work / "xyz.npy")
        colors = np.load(work / "colors.npy")
        origin = np.load(work / "origin.npy")
        info["input_mb"] = (xyz.nbytes + colors.nbytes) / 2**20
        base = _rss_mb()
        if name.startswith("project"):
            from pirqa.cloud import PointCloud

            if name == "project_1cpu":  # for comparison with Open3D on one CPU
                import numba

                _pin_to_one_cpu()
                numba.set_num_threads(1)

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
            info["warm_peak_mb"] = base_peak
            if name == "project":
                from pirqa.mcop import save_mcop

                save_mcop(work / "building.npz", image)
        else:
            info.update(_open3d_stage(name, xyz, work, repeats, times))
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


def _pin_to_one_cpu() -> None:
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def open3d_camera(xyz, shape, view: str):
    """Points in an Open3D camera frame (x right, y down, z forward) and the intrinsics.

    ``all_in_view``: 30 m in front of the building's long side, the intrinsics fitted to the
    points' extent so that all of them fall in the image and fill it. ``culled``: 30 m above
    the building, 60 degrees wide, square pixels (most points fall outside the image).
    """
    import numpy as np

    h, w = shape
    c = xyz - xyz.mean(axis=0)
    if view == "culled":
        cam = c + np.array([0, 0, 30.0], dtype=np.float32)
        f = 0.5 * w / np.tan(np.radians(30))
        return cam.astype(np.float32), np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    ext = c.max(axis=0) - c.min(axis=0)
    along, across = (0, 1) if ext[0] >= ext[1] else (1, 0)
    cam = np.stack([c[:, along], -c[:, 2], c[:, across] + 30.0], axis=1).astype(np.float32)
    px = cam[:, 0].astype(np.float64) / cam[:, 2]
    py = cam[:, 1].astype(np.float64) / cam[:, 2]
    fx = (w - 1) / (px.max() - px.min())
    fy = (h - 1) / (py.max() - py.min())
    return cam, np.array([[fx, 0, -fx * px.min()], [0, fy, -fy * py.min()], [0, 0, 1]])


def _open3d_stage(name: str, xyz, work: Path, repeats: int, times: list) -> dict:
    import numpy as np

    if name.endswith("_1cpu"):  # before Open3D starts its thread pool
        _pin_to_one_cpu()
    import open3d as o3d

    h, w = json.loads((work / "shape.json").read_text())
    view = "culled" if name == "open3d_culled" else "all_in_view"
    cam, k = open3d_camera(xyz, (h, w), view)
    u = k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2]
    v = k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]
    in_view = float(np.mean((u >= 0) & (u < w) & (v >= 0) & (v < h) & (cam[:, 2] > 0)))
    del u, v
    dev = o3d.core.Device("CPU:0")
    pts = o3d.t.geometry.PointCloud(dev)
    pts.point.positions = o3d.core.Tensor(cam, o3d.core.float32, dev)
    del cam
    intr = o3d.core.Tensor(k, o3d.core.float64)
    extr = o3d.core.Tensor(np.eye(4), o3d.core.float64)
    for _ in range(repeats + 1):
        t = time.perf_counter()
        img = pts.project_to_depth_image(w, h, intr, extr, depth_scale=1.0, depth_max=100.0)
        times.append(time.perf_counter() - t)
    del times[0]  # warm-up
    return {"shape": [h, w], "view": view, "cpus": len(os.sched_getaffinity(0)),
            "points_in_view": in_view,
            "nonzero_pixels": int((np.asarray(img.as_tensor().numpy()) > 0).sum())}


OPEN3D_STAGES = ("open3d_all_in_view", "open3d_all_in_view_1cpu", "open3d_culled")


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
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        prep = prepare(work, args.points)
        results = {"prepare": prep}
        for stage in ("read", "project"):
            results[stage] = run_stage(stage, tmp, args.repeats)
        (work / "shape.json").write_text(json.dumps(results["project"]["shape"]))
        for stage in (*OPEN3D_STAGES, "project_1cpu"):
            results[stage] = run_stage(stage, tmp, args.repeats)
        results["reproject"] = run_stage("reproject", tmp, args.repeats)
    pr = results["project"]
    for stage in OPEN3D_STAGES:
        results[f"ratio_project_vs_{stage}"] = pr["median_s"] / results[stage]["median_s"]
    # the target is held to Open3D's fastest like-for-like configuration
    best = min(results[s]["median_s"] for s in OPEN3D_STAGES[:2])
    results["ratio_project_vs_open3d"] = pr["median_s"] / best
    # both on one CPU, all points in view
    one_cpu = results["open3d_all_in_view_1cpu"]["median_s"]
    results["ratio_project_1cpu_vs_open3d_1cpu"] = results["project_1cpu"]["median_s"] / one_cpu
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
