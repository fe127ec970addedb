"""Completion end to end (paper Fig. 3): ``P_out = R(C(MCOP(P_in)))``, then a Poisson mesh.

:func:`complete_structure` is the library call the ``complete`` job and ``pirqa complete``
share; :func:`write_artifacts` writes the files both deliver. Provenance is kept throughout:
every output point and mesh vertex says whether it was observed or synthesised.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from pirqa.cloud import PointCloud
from pirqa.errors import PirqaInputError
from pirqa.mcop import McopImage, crop_to_footprint, project_cloud, save_mcop
from pirqa.mcop.footprint import Footprint
from pirqa.mcop.image import DEPTH, ROT
from pirqa.mcop.preview import preview_arrays, write_previews
from pirqa.mcop.project import parse_guide
from pirqa.mcop.reproject import camera_positions, reproject_arrays
from pirqa.mesh import Mesh, estimate_normals, poisson_mesh, write_glb, write_mesh_ply

Progress = Callable[[str, float], None]

# where each stage ends, as a share of the whole job
STAGES = {"crop": 0.05, "project": 0.20, "inpaint": 0.60, "reproject": 0.70, "mesh": 0.95}


@dataclass
class Completion:
    """What one completion produced."""

    observed: PointCloud  # the structure's points, as read (cropped)
    image_in: McopImage
    image_out: McopImage  # every pixel filled; ``meta["observed_mask"]`` is not stored here
    cloud: PointCloud  # observed points unchanged + synthesised ones, extra["synthesised"]
    mesh: Mesh | None
    stats: dict = field(default_factory=dict)


def _no_progress(stage: str, fraction: float) -> None:
    pass


def complete_structure(cloud: PointCloud, footprint: Footprint, generator, *,
                       guide=None, pixel_size: float = 0.02, height_px: int | None = None,
                       crop_buffer: float = 1.5, tile: int | None = 1024,
                       device: str | None = None, mesh: bool = True, mesh_depth: int = 9,
                       progress: Progress = _no_progress) -> Completion:
    """Complete one structure.

    Parameters
    ----------
    cloud : PointCloud
        The site or structure cloud (it is cropped by the footprint).
    footprint : Footprint
    generator : pirqa.model.Generator
    guide : optional
        A target height: one number, heights along the footprint, or an outline
        (see :func:`pirqa.mcop.project.parse_guide`). It places the rotation channel's
        turns before inpainting, so the restoration reaches that height.
    tile : int or None
        Columns per inference tile (bounded memory); None for whole-image inference.
    progress : callable(stage, fraction)
        Called as each stage ends, with the share of the job done.
    """
    from pirqa.model import inpaint

    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def done(stage: str, t: float) -> float:
        timings[stage] = round(time.perf_counter() - t, 3)
        progress(stage, STAGES[stage])
        return time.perf_counter()

    t = time.perf_counter()
    observed = crop_to_footprint(cloud, footprint, buffer_m=crop_buffer)
    t = done("crop", t)
    image_in = project_cloud(observed, footprint, pixel_size=pixel_size, height_px=height_px,
                             guide=parse_guide(guide))
    t = done("project", t)
    channels = inpaint(generator, image_in.channels, image_in.mask, tile=tile, device=device)
    image_out = completed_image(image_in, channels)
    t = done("inpaint", t)
    synth_xyz, synth_rgb, synth_cam, stats = synthesised_points(image_in, image_out, observed)
    merged = merge(observed, synth_xyz, synth_rgb)
    t = done("reproject", t)
    result_mesh = None
    if mesh:
        result_mesh = mesh_completion(image_in, image_out, observed, synth_xyz, synth_cam,
                                      synth_rgb, depth=mesh_depth)
        done("mesh", t)
    stats.update(points_observed=int(len(observed)), points_out=int(len(merged)),
                 pixels=int(image_in.mask.size), pixels_observed=int(image_in.mask.sum()),
                 timings_s=timings, seconds=round(time.perf_counter() - t0, 3),
                 guide_max_m=float(image_in.guide.max()), guide_min_m=float(image_in.guide.min()))
    if result_mesh is not None:
        stats.update(mesh_vertices=int(len(result_mesh.vertices)),
                     mesh_faces=int(len(result_mesh.faces)),
                     mesh_synthesised_vertices=int(result_mesh.synthesised.sum()),
                     mesh_watertight=result_mesh.watertight_edges)
    return Completion(observed=observed, image_in=image_in, image_out=image_out, cloud=merged,
                      mesh=result_mesh, stats=stats)


def completed_image(image_in: McopImage, channels: np.ndarray) -> McopImage:
    """The completed MCOP image: the network's colours and depths everywhere, and the guide's
    rotation channel.

    The network predicts a rotation channel too (``L_reg`` trains it to turn by pi), but the
    reprojection uses the guide's: that is the user's target height, and it must hold
    exactly. How far the prediction strayed is kept in ``meta["rotation_sum_error_rad"]``.
    """
    channels = np.array(channels, dtype=np.float32, copy=True)
    predicted = channels[ROT].astype(np.float64)
    channels[ROT] = image_in.channels[ROT]
    image = image_in.with_channels(channels, mask=np.ones_like(image_in.mask))
    return dataclasses.replace(image, meta={
        **image_in.meta, "completed": True, "observed_fraction": float(image_in.mask.mean()),
        "rotation_sum_error_rad": float(np.abs(predicted.sum(axis=0) - np.pi).mean())})


def within_footprint(image: McopImage) -> np.ndarray:
    """(W,) bool: the columns that lie along the drawn footprint. An open footprint (a
    wall) is imaged a little past both ends, so that the wall's ends are seen; nothing is
    restored there, or every wall would grow by that much."""
    keep = np.ones(image.width, dtype=bool)
    extension = float(image.meta.get("end_extension_m", 0.0))
    for path in image.paths:
        if path.closed or extension <= 0:
            continue
        s = (np.arange(path.width) + 0.5) * image.column_spacing
        length = path.width * image.column_spacing
        keep[path.columns] = (s >= extension) & (s <= length - extension)
    return keep


def synthesised_points(image_in: McopImage, image_out: McopImage, observed: PointCloud, *,
                       max_depth: float = 4.0):
    """Reproject the filled pixels and keep those that add something.

    A filled pixel becomes a point unless its depth is implausible (not in (0, max_depth)),
    it lies below the ground, or an observed point is within 1.5 pixels of it (evidence wins
    over restoration). Points closer than a pixel to each other are merged.

    Returns local xyz (M, 3), colours (M, 3), camera positions (M, 3) and counts.
    """
    p = image_in.pixel_size
    filled = ~image_in.mask & within_footprint(image_in)[None, :]
    depth = image_out.channels[DEPTH]
    filled &= np.isfinite(depth) & (depth > 0) & (depth < max_depth)
    xyz, rows, cols = reproject_arrays(image_out, filled)
    keep = xyz[:, 2] >= image_out.ground[cols] - p
    if len(observed):
        dist, _ = cKDTree(observed.xyz).query(xyz, distance_upper_bound=1.5 * p, workers=-1)
        keep &= ~np.isfinite(dist)
    xyz, rows, cols = xyz[keep], rows[keep], cols[keep]
    # merge synthesised points closer than a pixel (both paths may restore the same top)
    voxel = np.floor(xyz / p).astype(np.int64)
    _, first = np.unique(voxel, axis=0, return_index=True)
    first.sort()
    xyz, rows, cols = xyz[first], rows[first], cols[first]
    rgb = np.clip(image_out.channels[0:3][:, rows, cols].T, 0, 1)
    cams = camera_positions(image_out, rows, cols)
    stats = {"pixels_filled": int((~image_in.mask).sum()), "points_synthesised": int(len(xyz))}
    return xyz, rgb.astype(np.float32), cams, stats


def merge(observed: PointCloud, synth_xyz: np.ndarray, synth_rgb: np.ndarray) -> PointCloud:
    """The observed points, unchanged and first, then the synthesised ones, flagged."""
    n, m = len(observed), len(synth_xyz)
    colors = observed.colors if observed.colors is not None else np.full((n, 3), 0.5, np.float32)
    extra = {}
    for name, values in observed.extra.items():
        values = np.asarray(values)
        if name in ("synthesised", "row", "col"):
            continue
        extra[name] = np.concatenate([values, np.zeros(m, dtype=values.dtype)])
    extra["synthesised"] = np.concatenate([np.zeros(n, np.uint8), np.ones(m, np.uint8)])
    return PointCloud(xyz=np.concatenate([observed.xyz, synth_xyz.astype(np.float32)]),
                      origin=observed.origin.copy(),
                      colors=np.concatenate([colors, synth_rgb]).astype(np.float32),
                      crs=observed.crs, scale=observed.scale, las_offset=observed.las_offset,
                      extra=extra)


def mesh_completion(image_in: McopImage, image_out: McopImage, observed: PointCloud,
                    synth_xyz: np.ndarray, synth_cam: np.ndarray, synth_rgb: np.ndarray, *,
                    depth: int = 9) -> Mesh:
    """Poisson-mesh the observed pixels' points and the synthesised points, normals turned
    towards the cameras that imaged them, trimmed where the support is thin."""
    obs_xyz, rows, cols = reproject_arrays(image_in)
    obs_cam = camera_positions(image_in, rows, cols)
    obs_rgb = np.clip(image_in.channels[0:3][:, rows, cols].T, 0, 1)
    xyz = np.concatenate([obs_xyz, synth_xyz])
    cams = np.concatenate([obs_cam, synth_cam])
    rgb = np.concatenate([obs_rgb, synth_rgb])
    flags = np.concatenate([np.zeros(len(obs_xyz), np.uint8), np.ones(len(synth_xyz), np.uint8)])
    p = image_in.pixel_size
    normals = estimate_normals(xyz, cams, radius=4 * p)
    return poisson_mesh(xyz, normals, rgb, flags, origin=image_in.origin, crs=image_in.crs,
                        depth=depth, max_gap=3 * p)


# --------------------------------------------------------------------------- artifacts

ARTIFACTS = {
    "completed.ply": "application/x-ply",
    "completed.laz": "application/vnd.laszip",
    "mesh.ply": "application/x-ply",
    "mesh.glb": "model/gltf-binary",
    "input.mcop.npz": "application/x-npz",
    "output.mcop.npz": "application/x-npz",
    "before_after.png": "image/png",
    "report.json": "application/json",
}


def before_after_picture(image_in: McopImage, image_out: McopImage) -> np.ndarray:
    """Three bands, top to bottom: the observed MCOP colours (missing in magenta), the
    completion, and the completion with restored pixels tinted cyan (provenance)."""
    before = preview_arrays(image_in)["color"]
    after = preview_arrays(image_out)["color"]
    marked = after.astype(np.float32)
    restored = ~image_in.mask[::-1]
    marked[restored] = 0.45 * marked[restored] + 0.55 * np.array([0, 220, 255])
    gap = np.full((6, before.shape[1], 3), 255, np.uint8)
    return np.concatenate([before, gap, after, gap, marked.astype(np.uint8)])


def write_artifacts(result: Completion, out_dir: str | Path, *, model: str = "",
                    model_ref: str = "") -> dict:
    """Write every artifact of a completion into ``out_dir``; return {name: path}.

    ``model_ref`` names the exact model in report.json: a model version id, or
    ``shipped:<sha256 prefix>`` (:func:`pirqa.versions.model_ref`)."""
    from PIL import Image

    from pirqa.io import write_cloud

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    write_cloud(out / "completed.ply", result.cloud)
    paths["completed.ply"] = out / "completed.ply"
    write_cloud(out / "completed.laz", result.cloud)
    paths["completed.laz"] = out / "completed.laz"
    if result.mesh is not None:
        write_mesh_ply(out / "mesh.ply", result.mesh)
        write_glb(out / "mesh.glb", result.mesh)
        paths["mesh.ply"], paths["mesh.glb"] = out / "mesh.ply", out / "mesh.glb"
    save_mcop(out / "input.mcop.npz", result.image_in)
    save_mcop(out / "output.mcop.npz", result.image_out)
    paths["input.mcop.npz"], paths["output.mcop.npz"] = (out / "input.mcop.npz",
                                                          out / "output.mcop.npz")
    for name, image in (("input", result.image_in), ("output", result.image_out)):
        for path in write_previews(image, out / "previews", prefix=f"{name}_"):
            paths[f"previews/{path.name}"] = path
    Image.fromarray(before_after_picture(result.image_in, result.image_out)).save(
        out / "before_after.png")
    paths["before_after.png"] = out / "before_after.png"
    report = {"model": model, "model_ref": model_ref, "crs": result.cloud.crs, **result.stats,
              "provenance": "points and mesh vertices with synthesised=1 were restored by the "
                            "model; they are not evidence"}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    paths["report.json"] = out / "report.json"
    return paths


def default_model_path() -> Path:
    """The shipped demo model (a ``tiny`` generator trained on synthetic structures)."""
    path = Path(__file__).parent / "models" / "pirqa-tiny-synth.pt"
    if not path.exists():
        raise PirqaInputError(f"the shipped model is missing ({path}); pass --model CKPT")
    return path
