"""What one structure's job reads of an indexed survey: bytes over the object store's range
requests, as the projector and the inferencer read them (``RangedObject`` over a store, laspy's
``CopcReader`` through ``read_copc``), against the size of the COPC index.

The survey is ``--structures`` synthetic eroded walls on a square grid 30 m apart, one LAZ
(:func:`pirqa.synth.make_survey`);
it is indexed with each ``--node-points`` (the index job's param; 50000 is its default) and
the first five structures are read by their footprint's bounds (grown by the 1.5 m crop
buffer) from a local store.

Usage: python bench/site_reads_bench.py [--structures 36] [--node-points 1000 50000]
                                        [--workdir DIR]
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from pathlib import Path


def survey(k: int, work: Path) -> tuple[Path, list[dict]]:
    from pirqa.io import write_cloud
    from pirqa.synth import make_survey

    cloud, footprints = make_survey(k, spacing=30.0, n_points=40_000)
    path = work / "survey.laz"
    write_cloud(path, cloud)
    print(f"{k} walls, {len(cloud):,} points, {path.stat().st_size:,} bytes")
    return path, footprints


def main() -> None:
    from pirqa.io.copc import index_copc, read_copc
    from pirqa.mcop.footprint import footprint_bounds, parse_footprint
    from pirqa.storage import LocalStore, RangedObject

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--structures", type=int, default=36)
    ap.add_argument("--node-points", type=int, nargs="+", default=[1_000, 50_000])
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="pirqa-site-reads-"))
    work.mkdir(parents=True, exist_ok=True)
    path, footprints = survey(args.structures, work)
    store = LocalStore(work / "store", secret_key="bench")
    for node in args.node_points:
        t = time.perf_counter()
        report = index_copc(path, work / "survey.copc.laz", node_points=node)
        seconds = time.perf_counter() - t
        store.put_file("site/survey.copc.laz", work / "survey.copc.laz")
        shares, times, points = [], [], []
        for fp in footprints[:5]:
            ranged = RangedObject(store, "site/survey.copc.laz")
            t = time.perf_counter()
            cloud = read_copc(io.BufferedReader(ranged, buffer_size=1 << 14),
                              footprint_bounds(parse_footprint(fp), 1.5))
            times.append(time.perf_counter() - t)
            shares.append(ranged.bytes_read / ranged.size)
            points.append(len(cloud))
        print(f"node_points {node}: index {seconds:.1f} s, {report['nodes']} nodes, "
              f"{ranged.size:,} bytes; one structure ({statistics.median(points):,.0f} points) "
              f"reads {statistics.mean(shares):.1%} of it (max {max(shares):.1%}) in "
              f"{statistics.median(times) * 1000:.0f} ms")


if __name__ == "__main__":
    main()
