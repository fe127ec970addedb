"""``pirqa reproject``: an MCOP file -> a coloured cloud in the original coordinates."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("reproject", help="map an MCOP image back to a point cloud")
    p.add_argument("mcop", help="MCOP file (.npz)")
    p.add_argument("--out", required=True, help="output cloud (.ply, .las, .laz, .xyz)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pirqa.io import write_cloud
    from pirqa.mcop import load_mcop, reproject
    from pirqa.progress import step

    image = load_mcop(args.mcop)
    with step("reprojecting"):
        cloud = reproject(image)
    with step(f"writing {args.out}"):
        write_cloud(args.out, cloud)
    print(f"{args.out}: {len(cloud):,} points")
    return 0
