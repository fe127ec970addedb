"""``pirqa project``: a cloud and its footprint -> an MCOP file (and previews)."""

from __future__ import annotations

from pirqa.commands._args import guide


def register(sub) -> None:
    p = sub.add_parser("project", help="project a structure's cloud into an MCOP image")
    p.add_argument("cloud", help="point cloud (.ply, .las, .laz, .xyz, .txt; a COPC survey "
                                 "from `pirqa index` is read only within the footprint)")
    p.add_argument("--footprint", required=True,
                   help="GeoJSON footprint of the structure, or of several named ones "
                        "(a 'name' property each)")
    p.add_argument("--out", required=True,
                   help="output MCOP file (.npz); for several structures a folder that "
                        "gets NAME.npz for each")
    p.add_argument("--pixel-size", type=float, default=None,
                   help="metres per pixel (default 0.02, coarser if the guide needs it)")
    p.add_argument("--height-px", type=int, default=None,
                   help="image height in pixels (default: 256 or 384, whichever fits)")
    p.add_argument("--guide-height", type=guide, default=None,
                   help="expected height above ground in metres; heights along the "
                        "footprint separated by commas; or JSON {\"per_metre\": [...]} / "
                        "{\"outline\": [[distance_m, height_m], ...]} (default: the "
                        "footprint's expected_height_m, else the highest points)")
    p.add_argument("--camera-distance", type=float, default=0.25,
                   help="distance of the slit camera from the faces, metres")
    p.add_argument("--crop-buffer", type=float, default=1.5,
                   help="keep points within this many metres of the footprint")
    p.add_argument("--deshadow", choices=("match", "mask"), default=None,
                   help="correct points flagged as shadowed (a 'shadow' attribute)")
    p.add_argument("--previews", metavar="DIR", default=None, help="also write PNG previews")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from pirqa.commands._structures import structure_clouds
    from pirqa.errors import PirqaInputError
    from pirqa.io import read_crs
    from pirqa.mcop.footprint import load_footprints

    structures = load_footprints(args.footprint, read_crs(args.cloud))
    out = Path(args.out)
    if len(structures) > 1 and out.suffix.lower() == ".npz":
        raise PirqaInputError(f"the footprint file holds {len(structures)} structures: give "
                              f"--out a folder, which gets NAME.npz for each", source="--out")
    for name, footprint, cloud in structure_clouds(args.cloud, structures,
                                                   buffer_m=args.crop_buffer):
        _project(args, footprint, cloud, out if len(structures) == 1 else out / f"{name}.npz")
    return 0


def _project(args, footprint, cloud, out) -> None:
    from pirqa.mcop import crop_to_footprint, project_cloud, save_mcop
    from pirqa.mcop.project import DEFAULT_PIXEL_SIZE, parse_guide
    from pirqa.mcop.units import Lengths, cloud_frame
    from pirqa.progress import step

    # settings are metres; a cloud in feet is projected in feet (its MCOP file stays in feet),
    # a footprint that declares another CRS is reprojected to the cloud's: as the workers do
    guide = parse_guide(args.guide_height) if args.guide_height is not None \
        else footprint.expected_height_m
    frame = cloud_frame(cloud.crs, footprint, Lengths(
        pixel_size=args.pixel_size, crop_buffer=args.crop_buffer,
        camera_distance=args.camera_distance, guide=guide), source=args.cloud,
        default_pixel_size=DEFAULT_PIXEL_SIZE)
    footprint, lengths = frame.footprint, frame.lengths
    with step("cropping by the footprint"):
        cloud = crop_to_footprint(cloud, footprint, buffer_m=lengths.crop_buffer)
    with step(f"projecting {len(cloud):,} points"):
        image = project_cloud(cloud, footprint, pixel_size=lengths.pixel_size,
                              height_px=args.height_px, guide=lengths.guide,
                              camera_distance=lengths.camera_distance,
                              corner_radius=lengths.corner_radius,
                              end_extension=lengths.end_extension, units=frame.units)
    if args.deshadow:
        from pirqa.mcop.deshadow import deshadow

        image = deshadow(image, method=args.deshadow)
    with step(f"writing {out}"):
        save_mcop(out, image)
    if args.previews:
        from pirqa.mcop.preview import write_previews

        write_previews(image, args.previews)
    share = image.mask.mean()
    print(f"{out}: {image.height} x {image.width} MCOP image of {image.pixel_size:.4g} "
          f"{frame.units.name} pixels from {len(cloud):,} points, {share:.1%} of pixels observed")
