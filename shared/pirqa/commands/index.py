"""``pirqa index``: a survey's LAS/LAZ cloud -> a COPC file that structures are read from."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("index", help="index a survey cloud into COPC (SITE.copc.laz)",
                       description="Write the survey as a cloud-optimised point cloud, so that "
                                   "`pirqa project` and `pirqa complete` read only each "
                                   "structure's bounds from it.")
    p.add_argument("cloud", type=Path, help="the survey (.las or .laz)")
    p.add_argument("--out", type=Path, default=None,
                   help="the COPC file (default: beside the survey, SITE.copc.laz)")
    p.add_argument("--node-points", type=int, default=None,
                   help="points an octree node keeps before it splits (default: 50000)")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys
    import time

    from pirqa.errors import PirqaInputError
    from pirqa.io.copc import NODE_POINTS, check_index_target, index_copc

    source: Path = args.cloud
    if source.suffix.lower() not in (".las", ".laz"):
        raise PirqaInputError("pirqa index reads LAS or LAZ surveys", source=str(source))
    stem = source.name[:-len(".copc.laz")] if source.name.lower().endswith(".copc.laz") \
        else source.stem
    target = args.out or source.with_name(f"{stem}.copc.laz")
    check_index_target(source, target)
    node_points = args.node_points or NODE_POINTS
    if node_points < 100:
        raise PirqaInputError("must be at least 100", source="--node-points")
    tty = sys.stderr.isatty()

    def progress(stage: str, fraction: float) -> None:
        if tty:
            print(f"\r  {stage:<7} [{fraction:>4.0%}]", end="", file=sys.stderr, flush=True)

    t = time.perf_counter()
    report = index_copc(source, target, node_points=node_points, progress=progress)
    if tty:
        print(file=sys.stderr)
    print(f"{target}: {report['points']:,} points in {report['nodes']:,} octree nodes, "
          f"{report['levels']} levels, {time.perf_counter() - t:.1f} s")
    return 0
