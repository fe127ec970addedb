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
    p.add_argument("--guide-height", type=guide, default=None,
                   help="target height in metres; or heights along the footprint "
                        "'2.0,2.4,2.6'; or JSON {\"per_metre\": [...]} / "
                        "{\"outline\": [[distance_m, height_m], ...]}")
    p.add_argument("--pixel-size", type=float, default=0.02)
    p.add_argument("--height-px", type=int, default=None)
    p.add_argument("--tile", type=int, default=1024,
                   help="columns per inference tile (0: whole image at once)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    p.add_argument("--no-mesh", action="store_true", help="skip the Poisson mesh")
    p.add_argument("--mesh-depth", type=int, default=9, help="Poisson octree depth")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from pirqa.commands._structures import structure_clouds
    from pirqa.complete import complete_structure, default_model_path, write_artifacts
    from pirqa.mcop.footprint import load_footprints
    from pirqa.model import load_generator

    structures = load_footprints(args.footprint)
    model = args.model or str(default_model_path())
    device = args.device
    if device is None:
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    generator = load_generator(model, map_location=device)
    tty = sys.stderr.isatty()

    def progress(stage: str, fraction: float) -> None:
        if tty:
            print(f"  {stage:<10} done  [{fraction:>4.0%}]", file=sys.stderr, flush=True)

    from pirqa.versions import model_file_ref

    many = len(structures) > 1
    for name, footprint, cloud in structure_clouds(args.cloud, structures, buffer_m=1.5):
        out_dir = Path(args.out_dir) / name if many else Path(args.out_dir)
        result = complete_structure(cloud, footprint, generator, guide=args.guide_height,
                                    pixel_size=args.pixel_size, height_px=args.height_px,
                                    tile=args.tile or None, device=device,
                                    mesh=not args.no_mesh, mesh_depth=args.mesh_depth,
                                    progress=progress)
        paths = write_artifacts(result, out_dir, model=model,
                                model_ref=model_file_ref(model, shipped=not args.model))
        s = result.stats
        print(f"{out_dir}: {s['points_observed']:,} observed + {s['points_synthesised']:,} "
              f"synthesised points (completed.ply/.laz, property 'synthesised'), "
              f"{len(paths)} files in {s['seconds']:.0f} s")
    return 0
