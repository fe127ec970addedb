"""``pirqa preview``: PNG pictures of an MCOP file's colour, depth, rotation and mask."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("preview", help="write PNG previews of an MCOP file")
    p.add_argument("mcop", help="MCOP file (.npz)")
    p.add_argument("--out-dir", required=True, help="folder for the PNG files")
    p.set_defaults(func=run)


def run(args) -> int:
    from pirqa.mcop import load_mcop
    from pirqa.mcop.preview import write_previews

    paths = write_previews(load_mcop(args.mcop), args.out_dir)
    print("\n".join(str(p) for p in paths))
    return 0
