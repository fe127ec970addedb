"""``pirqa complete``: the whole pipeline on one machine: project, inpaint, reproject, mesh."""

from __future__ import annotations

import sys

from pirqa.commands._args import guide


def register(sub) -> None:
    p = sub.add_parser("complete", help="restore a structure: MCOP, inpaint, reproject, mesh")
    p.add_argument("cloud", help="point cloud of the site or structure (.ply/.las/.laz/.xyz)")
    p.add_argument("--footprint", required=True,
                   help="GeoJSON footprint of the structure, or of several named ones "
                        "(a 'name' property each), each completed into OUT_DIR/NAME/")
    p.add_argument("--out-dir", required=True, help="folder for the artifacts")
    p.add_argument("--model", default=None,
                   help="generator checkpoint (default: the shipped tiny demo model)")
    p.add_argument("--method", default="model",
                   help="how the missing pixels are filled: model (the generator, default), "
                        "telea or ns (OpenCV), patchmatch (exemplar patches), quilt (course "
                        "quilting: blocks of observed pixels of the same rows)")
    # defaults: pirqa.complete's (not imported here, so that --help stays quick)
    p.add_argument("--adapt-minutes", type=float, default=None,
                   help="fine-tune the model on this structure's own observed windows for "
                        "up to this many minutes first (default 3; 0: no adaptation)")
    p.add_argument("--min-observed", type=float, default=None,
                   help="refuse when less than this share of the faces below the guide was "
                        "observed (default 0.1)")
    p.add_argument("--guide-height", type=guide, default=None,
                   help="target height in metres; or heights along the footprint "
                        "'2.0,2.4,2.6'; or JSON {\"per_metre\": [...]} / "
                        "{\"outline\": [[distance_m, height_m], ...]}")
    p.add_argument("--pixel-size", type=float, default=None,
                   help="metres per pixel (default 0.02, coarser if the guide needs it)")
    p.add_argument("--height-px", type=int, default=None,
                   help="image rows (default: enough to hold the guide and the turn)")
    p.add_argument("--tile", type=int, default=1024,
                   help="columns per inference tile (0: whole image at once)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    p.add_argument("--no-mesh", action="store_true", help="skip the Poisson mesh")
    p.add_argument("--mesh-depth", type=int, default=9, help="Poisson octree depth")
    p.set_defaults(func=run)


def run(args) -> int:
    import time
    from pathlib import Path

    from pirqa.commands._structures import structure_clouds
    from pirqa.complete import (
        DEFAULT_ADAPT_MINUTES,
        DEFAULT_MIN_OBSERVED,
        check_adapt_minutes,
        check_method,
        check_min_observed,
        complete_structure,
        default_model_path,
        write_artifacts,
    )
    from pirqa.io import read_crs
    from pirqa.mcop.footprint import load_footprints
    from pirqa.mcop.project import DEFAULT_PIXEL_SIZE, parse_guide
    from pirqa.mcop.units import Lengths, cloud_frame

    # bad settings are refused before anything is read
    method = check_method(args.method)
    adapt_minutes = check_adapt_minutes(DEFAULT_ADAPT_MINUTES if args.adapt_minutes is None
                                        else args.adapt_minutes)
    min_observed = check_min_observed(DEFAULT_MIN_OBSERVED if args.min_observed is None
                                      else args.min_observed)
    structures = load_footprints(args.footprint, read_crs(args.cloud))
    device = args.device
    generator, model, ref = None, "", ""
    if method == "model":
        import torch

        from pirqa.model import load_generator
        from pirqa.versions import model_file_ref

        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        model = args.model or str(default_model_path())
        generator = load_generator(model, map_location=device)
        ref = model_file_ref(model, shipped=not args.model)
    tty = sys.stderr.isatty()

    def progress(stage: str, fraction: float) -> None:
        if tty:
            print(f"  {stage:<10} done  [{fraction:>4.0%}]", file=sys.stderr, flush=True)

    many = len(structures) > 1
    clouds = structure_clouds(args.cloud, structures, buffer_m=1.5)
    while True:
        t_read = time.perf_counter()
        item = next(clouds, None)
        if item is None:
            break
        name, footprint, cloud = item
        t_read = time.perf_counter() - t_read
        out_dir = Path(args.out_dir) / name if many else Path(args.out_dir)
        # settings are metres; a cloud in feet is completed in feet (its outputs stay in
        # feet), a footprint that declares another CRS is reprojected: as the workers do
        guide = parse_guide(args.guide_height) if args.guide_height is not None \
            else footprint.expected_height_m
        frame = cloud_frame(cloud.crs, footprint, Lengths(pixel_size=args.pixel_size,
                                                          guide=guide),
                            source=args.cloud, default_pixel_size=DEFAULT_PIXEL_SIZE)
        lengths = frame.lengths
        result = complete_structure(cloud, frame.footprint, generator, method=method,
                                    guide=lengths.guide, pixel_size=lengths.pixel_size,
                                    crop_buffer=lengths.crop_buffer,
                                    camera_distance=lengths.camera_distance,
                                    corner_radius=lengths.corner_radius,
                                    end_extension=lengths.end_extension,
                                    observed_cell=lengths.observed_cell, units=frame.units,
                                    height_px=args.height_px,
                                    min_observed=min_observed,
                                    adapt_minutes=adapt_minutes, tile=args.tile or None,
                                    device=device, mesh=not args.no_mesh,
                                    mesh_depth=args.mesh_depth, progress=progress)
        # the read comes first in the report's stages (a COPC survey: this structure's bounds)
        result.stats["timings_s"] = {"read": round(t_read, 3), **result.stats["timings_s"]}
        paths = write_artifacts(result, out_dir, model=model, model_ref=ref)
        s = result.stats
        print(f"{out_dir}: {s['points_observed']:,} observed + {s['points_synthesised']:,} "
              f"synthesised points (completed.ply/.laz, property 'synthesised'), "
              f"{len(paths)} files in {s['seconds']:.0f} s; {s['observed_share']:.0%} of the "
              f"faces observed, {s['image_size']['height_px']} rows of "
              f"{s['image_size']['pixel_size']:.4g} {frame.units.name}, method {method}")
    return 0
