"""Completion end to end (paper Fig. 3): ``P_out = R(C(MCOP(P_in)))``, then a Poisson mesh.

:func:`complete_structure` is the library call the ``complete`` job and ``pirqa complete``
share; :func:`write_artifacts` writes the files both deliver. Provenance is kept throughout:
every output point and mesh vertex says whether it was observed or synthesised.

The stages (DESIGN.md §4): crop, project (the image sized to hold the guide), the evidence
gate (:func:`observed_share` of the faces; refused below ``min_observed``), site adaptation
of the model (``pirqa.train.adapt`` within a time budget), inpainting by the chosen
``method`` (:data:`METHODS`: the model, or a classical fill), reprojection with the guide's
rotation, merge, mesh.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pirqa.cloud import PointCloud
from pirqa.errors import PirqaInputError
from pirqa.mcop import McopImage, crop_to_footprint, project_cloud, save_mcop
from pirqa.mcop.footprint import Footprint
from pirqa.mcop.image import DEPTH, ROT
from pirqa.mcop.preview import PNG_LEVEL, preview_arrays, write_previews
from pirqa.mcop.project import parse_guide
from pirqa.mcop.reproject import camera_positions, reproject_arrays
from pirqa.mcop.units import METRES, Units
from pirqa.mesh import Mesh, estimate_normals, poisson_mesh, write_glb, write_mesh_ply
from pirqa.params import (  # noqa: F401  (the defaults are re-exported for the CLI)
    COMPLETION_METHODS,
    DEFAULT_ADAPT_MINUTES,
    DEFAULT_MIN_OBSERVED,
    adapt_minutes_value,
    method_value,
    min_observed_value,
)

Progress = Callable[[str, float], None]

# where each stage ends, as a share of the whole job ("adapt" only runs for the model)
STAGES = {"crop": 0.05, "project": 0.10, "adapt": 0.45, "inpaint": 0.60, "reproject": 0.70,
          "mesh": 0.95}
METHODS = COMPLETION_METHODS  # what ``method`` may name


@dataclass
class Completion:
    """What one completion produced."""

    observed: PointCloud  # the structure's points, as read (cropped)
    image_in: McopImage
    image_out: McopImage  # every pixel filled; ``meta["observed_mask"]`` is not stored here
    cloud: PointCloud  # observed points unchanged + synthesised ones, extra["synthesised"]
    mesh: Mesh | None
    stats: dict = field(default_factory=dict)
    adapted: Any = None  # the site-adapted generator, when adaptation adopted new weights


def _no_progress(stage: str, fraction: float) -> None:
    pass


def _checked(check: Callable[[Any], Any], value: Any, source: str) -> Any:
    try:
        return check(value)
    except ValueError as exc:
        raise PirqaInputError(str(exc), source=source) from None


def check_method(method: str) -> str:
    """``method`` if it is one of :data:`METHODS`, else a PirqaInputError naming them."""
    return _checked(method_value, method, "method")


def check_adapt_minutes(minutes: float) -> float:
    """A site-adaptation budget in minutes: finite and not negative (0 disables it)."""
    return _checked(adapt_minutes_value, minutes, "adapt_minutes")


def check_min_observed(share: float) -> float:
    """An evidence threshold: a share of the faces between 0 and 1."""
    return _checked(min_observed_value, share, "min_observed")


def complete_structure(cloud: PointCloud, footprint: Footprint, generator=None, *,
                       method: str = "model", guide=None, pixel_size: float | None = None,
                       height_px: int | None = None, min_observed: float = DEFAULT_MIN_OBSERVED,
                       adapt_minutes: float = 0.0, adapt: Callable | None = None,
                       adapt_from: Sequence[tuple[str, Any]] = (),
                       crop_buffer: float = 1.5, camera_distance: float = 0.25,
                       corner_radius: float = 0.5, end_extension: float = 1.0,
                       observed_cell: float = 0.1, units: Units = METRES,
                       tile: int | None = 1024,
                       device: str | None = None, mesh: bool = True, mesh_depth: int = 9,
                       progress: Progress = _no_progress) -> Completion:
    """Complete one structure.

    Parameters
    ----------
    cloud : PointCloud
        The site or structure cloud (it is cropped by the footprint).
    footprint : Footprint
    generator : pirqa.model.Generator, optional
        The completion model; needed for ``method="model"`` only.
    method : str
        ``"model"`` (the generator), or a classical fill: ``"telea"``, ``"ns"`` (OpenCV),
        ``"patchmatch"`` or ``"quilt"`` (course quilting; see :mod:`pirqa.evaluation.baselines`).
        Same artifacts either way.
    guide : optional
        A target height: one number, heights along the footprint, or an outline
        (see :func:`pirqa.mcop.project.parse_guide`). It places the rotation channel's
        turns before inpainting, so the restoration reaches that height.
    pixel_size, height_px : optional
        The image's pixel size (metres) and rows; what is left out is chosen so that the
        whole guided height fits (:func:`pirqa.mcop.project.size_image`). Both given and
        too small for the guide: PirqaInputError naming the limit.
    min_observed : float
        The evidence gate: refuse (PirqaInputError) when less than this share of the
        structure's faces below the guide was observed (:func:`observed_share`).
    adapt_minutes : float
        Site adaptation budget for ``method="model"``: fine-tune the generator on this
        structure's own observed windows first (``pirqa.train.adapt``); 0 disables it (the
        library default; the CLI and the job use :data:`DEFAULT_ADAPT_MINUTES`).
    adapt : callable, optional
        ``adapt(generator, image, *, budget_s, progress)``; default ``pirqa.train.adapt``.
    adapt_from : ``(name, generator)`` pairs
        Other starting models for the adaptation (the weights an earlier structure of the
        same site adapted to): it starts from whichever of them and ``generator`` does best
        on this structure's held-out columns (``adaptation.start`` in the report).
    crop_buffer, camera_distance, corner_radius, end_extension, observed_cell : float
        The crop around the footprint, the slit camera's distance from the faces, the arcs
        that round the footprint's corners, how far an open footprint is imaged past its
        ends, the evidence gate's cell (:func:`observed_share`).
    units : Units
        The cloud's units: every length given here is in them (metres for a cloud in
        metres; :func:`pirqa.mcop.units.cloud_frame` converts metre settings for a cloud in
        feet). The report names them (``length_unit``) and gives the guide in metres.
    tile : int or None
        Columns per inference tile (bounded memory); None for whole-image inference.
    progress : callable(stage, fraction)
        Called as each stage ends, with the share of the job done.
    """
    check_method(method)
    adapt_minutes = check_adapt_minutes(adapt_minutes)
    min_observed = check_min_observed(min_observed)
    if method == "model" and generator is None:
        raise PirqaInputError("the model method needs a generator", source="generator")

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
                             guide=parse_guide(guide), camera_distance=camera_distance,
                             corner_radius=corner_radius, end_extension=end_extension,
                             units=units)
    share = observed_share(image_in, cell_m=observed_cell)
    if share < min_observed:
        raise InsufficientEvidence(share, min_observed, image_in.meta.get("image_size"))
    t = done("project", t)
    adaptation, adapted = None, None
    if method == "model" and adapt_minutes > 0:
        adaptation, adapted, generator = adapt_generator(
            generator, image_in, budget_s=60.0 * adapt_minutes, adapt=adapt,
            alternatives=adapt_from,
            progress=lambda f: progress("adapt", STAGES["project"] + min(max(f, 0.0), 1.0)
                                        * (STAGES["adapt"] - STAGES["project"])))
        t = done("adapt", t)
    channels = inpaint_channels(image_in, method=method, generator=generator, tile=tile,
                                device=device)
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
    stats.update(method=method, observed_share=round(share, 4), min_observed=min_observed,
                 image_size=image_in.meta.get("image_size"),
                 points_observed=int(len(observed)), points_out=int(len(merged)),
                 pixels=int(image_in.mask.size), pixels_observed=int(image_in.mask.sum()),
                 timings_s=timings, seconds=round(time.perf_counter() - t0, 3),
                 length_unit=units.name,
                 guide_max_m=float(image_in.guide.max()) * units.vertical,
                 guide_min_m=float(image_in.guide.min()) * units.vertical)
    stats["texture"] = texture_stats(image_in, image_out)
    if adaptation is not None:
        stats["adaptation"] = adaptation
    if result_mesh is not None:
        stats.update(mesh_vertices=int(len(result_mesh.vertices)),
                     mesh_faces=int(len(result_mesh.faces)),
                     mesh_synthesised_vertices=int(result_mesh.synthesised.sum()),
                     mesh_watertight=result_mesh.watertight_edges)
    return Completion(observed=observed, image_in=image_in, image_out=image_out, cloud=merged,
                      mesh=result_mesh, stats=stats, adapted=adapted)


def inpaint_channels(image: McopImage, *, method: str, generator=None, tile: int | None = 1024,
                     device: str | None = None) -> np.ndarray:
    """(5, H, W) float32 channels of ``image`` with every pixel filled by ``method``."""
    if check_method(method) == "model":
        from pirqa.model import inpaint

        return inpaint(generator, image.channels, image.mask, tile=tile, device=device)
    from pirqa.evaluation.baselines import classical_inpaint

    return classical_inpaint(image.channels, image.mask, method)


def adapt_generator(generator, image: McopImage, *, budget_s: float, adapt: Callable | None,
                    progress: Callable[[float], None],
                    alternatives: Sequence[tuple[str, Any]] = ()) -> tuple[dict, Any, Any]:
    """Fine-tune ``generator`` (or the best of ``alternatives``) on ``image``'s own observed
    windows within ``budget_s`` (:func:`pirqa.train.adapt`, or ``adapt`` with its signature).

    Returns the report (budget, steps, seconds, held-out scores before and after, their
    gain, adopted, why, which start), the adapted generator (None when not adopted: no new
    weights) and the generator to inpaint with (the adapted one, else the best start).
    """
    if adapt is None:
        from pirqa.train import adapt as default_adapt

        adapt = default_adapt
    extra: dict[str, Any] = {"alternatives": list(alternatives)} if alternatives else {}
    result = adapt(generator, image, budget_s=budget_s, progress=progress, **extra)
    before, after = _plain(result.score_before), _plain(result.score_after)
    gain = before - after if isinstance(before, float) and isinstance(after, float) else None
    report = {"budget_s": budget_s, "adopted": bool(result.adopted), "steps": int(result.steps),
              "seconds": round(float(result.seconds), 3), "score_before": before,
              "score_after": after, "gain": gain, "reason": str(result.reason)}
    if getattr(result, "curve", None):  # the held-out score of each snapshot, and the one kept
        report["best_step"] = int(getattr(result, "best_step", 0))
        report["curve"] = [[int(k), float(v)] for k, v in result.curve]
    if alternatives:
        report["start"] = str(getattr(result, "start", "given"))
        report["start_scores"] = _plain(getattr(result, "start_scores", {}))
    return report, (result.generator if result.adopted else None), result.generator


def _plain(value):
    """A score as JSON can hold it (a number, or a dict of numbers)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return None if value is None else float(value)


def face_pixels(image: McopImage) -> np.ndarray:
    """(H, W) bool: the pixels of the structure's faces, below the guide (the rows before
    each column's first turn) in the columns along the footprint."""
    rot = image.channels[ROT]
    turn = np.where((rot > 0).any(axis=0), np.argmax(rot > 0, axis=0), image.height)
    rows = np.arange(image.height)[:, None] < turn[None, :]
    return rows & within_footprint(image)[None, :]


def texture_stats(image_in: McopImage, image_out: McopImage) -> dict:
    """How the restored texture compares with the evidence (no truth needed).

    On the structure's faces (:func:`face_pixels`): the mean colour (0..255) of the restored
    and of the observed pixels, and their local spread: the colour standard deviation in
    5 x 5 neighbourhoods (x 255), each computed over pixels of its own kind only (restored
    pixels among restored ones, observed among observed), with the ratio restored over
    observed. A flat fill has a ratio near 0; a restoration as textured as the site's own
    stone near 1.
    """
    faces = face_pixels(image_in)
    restored, observed = faces & ~image_in.mask, faces & image_in.mask
    out: dict = {"restored_pixels": int(restored.sum()), "observed_pixels": int(observed.sum())}
    if not restored.any() or not observed.any():
        return out
    rgb = np.clip(np.nan_to_num(image_out.channels[:3]), 0.0, 1.0)
    s_r = float(_masked_spread(rgb, restored)[restored].mean())
    s_o = float(_masked_spread(rgb, observed)[observed].mean())
    out.update(color_mean_restored=[round(float(v) * 255, 2) for v in rgb[:, restored].mean(1)],
               color_mean_observed=[round(float(v) * 255, 2) for v in rgb[:, observed].mean(1)],
               spread_restored=round(s_r * 255, 3), spread_observed=round(s_o * 255, 3),
               spread_ratio_to_observed=round(s_r / max(s_o, 1e-9), 4))
    return out


def _masked_spread(rgb: np.ndarray, where: np.ndarray, size: int = 5) -> np.ndarray:
    """(H, W) mean over channels of the colour standard deviation of the ``where`` pixels
    in each ``size`` x ``size`` neighbourhood."""
    from scipy.ndimage import uniform_filter

    w = where.astype(np.float64)
    n = np.maximum(uniform_filter(w, size, mode="constant"), 1e-12)
    x = rgb.astype(np.float64) * w
    mean = uniform_filter(x, (1, size, size), mode="constant") / n
    sq = uniform_filter(x * rgb, (1, size, size), mode="constant") / n
    return np.sqrt(np.clip(sq - mean * mean, 0.0, None)).mean(axis=0)


def observed_share(image: McopImage, *, cell_m: float = 0.1) -> float:
    """The share of the structure's faces (:func:`face_pixels`) that was observed.

    Counted in cells of about ``cell_m`` (in the image's units, as its ``pixel_size``: 0.1 m
    is 0.328 ft for a cloud in feet; square blocks of pixels): a face pixel counts as
    observed when its cell holds an observed pixel, so that a sparse scan of a whole face
    (points farther apart than a pixel, say 4 cm at 2 cm pixels) is not mistaken for a
    missing one; erosion and unscanned faces are far larger than a cell.
    """
    faces = face_pixels(image)
    if not faces.any():
        return 0.0
    k = max(1, int(round(cell_m / image.pixel_size)))
    h, w = faces.shape
    hp, wp = -(-h // k) * k, -(-w // k) * k
    seen = np.zeros((hp, wp), dtype=bool)
    seen[:h, :w] = image.mask & faces
    cells = seen.reshape(hp // k, k, wp // k, k).any(axis=(1, 3))
    covered = np.repeat(np.repeat(cells, k, axis=0), k, axis=1)[:h, :w]
    return float(covered[faces].mean())


class InsufficientEvidence(PirqaInputError):
    """Too little of the structure's faces was observed to restore it (the evidence gate)."""

    def __init__(self, share: float, minimum: float, image_size: dict | None = None) -> None:
        self.share, self.minimum, self.image_size = share, minimum, image_size
        super().__init__(evidence_message(share, minimum), source="min_observed")


def evidence_message(share: float, minimum: float) -> str:
    """The one line that refuses a structure with too little evidence."""
    return (f"only {share:.1%} of the structure's faces below the guide were observed, under "
            f"the minimum of {minimum:.1%}: the restoration would be mostly invented (an aerial "
            f"scan sees roofs, not walls); to restore it anyway, lower min_observed "
            f"(--min-observed {math.floor(share * 1000) / 1000:g} on the command line)")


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
    _, first = np.unique(voxel_keys(xyz, p), return_index=True)
    first.sort()
    xyz, rows, cols = xyz[first], rows[first], cols[first]
    rgb = np.clip(image_out.channels[0:3][:, rows, cols].T, 0, 1)
    cams = camera_positions(image_out, rows, cols)
    stats = {"pixels_filled": int((~image_in.mask).sum()), "points_synthesised": int(len(xyz))}
    return xyz, rgb.astype(np.float32), cams, stats


def voxel_keys(xyz: np.ndarray, size: float) -> np.ndarray:
    """One int64 per point naming its cubic voxel of side ``size`` (a 1-D key: ``np.unique``
    on it is several times faster than on the (N, 3) voxel indices with ``axis=0``)."""
    if not len(xyz):
        return np.zeros(0, np.int64)
    voxel = np.floor(xyz / size).astype(np.int64)
    voxel -= voxel.min(axis=0)
    span = voxel.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        raise PirqaInputError(f"the restored points span {span.tolist()} voxels of {size} m; "
                              "too many to merge (is the pixel size far too small?)")
    return (voxel[:, 0] * span[1] + voxel[:, 1]) * span[2] + voxel[:, 2]


# per-point fields of synthetic data sets (pirqa.synth's ground truth), never in outputs
SYNTHETIC_DATA_FIELDS = ("truth_index",)


def merge(observed: PointCloud, synth_xyz: np.ndarray, synth_rgb: np.ndarray) -> PointCloud:
    """The observed points, unchanged and first, then the synthesised ones, flagged."""
    n, m = len(observed), len(synth_xyz)
    colors = observed.colors if observed.colors is not None else np.full((n, 3), 0.5, np.float32)
    extra = {}
    for name, values in observed.extra.items():
        values = np.asarray(values)
        if name in ("synthesised", "row", "col") or name in SYNTHETIC_DATA_FIELDS:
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
    "completed.copc.laz": "application/vnd.laszip+copc",
    "mesh.ply": "application/x-ply",
    "mesh.glb": "model/gltf-binary",
    "mesh_provenance.glb": "model/gltf-binary",
    "input.mcop.npz": "application/x-npz",
    "output.mcop.npz": "application/x-npz",
    "before_after.png": "image/png",
    "report.json": "application/json",
}


# how each output shows provenance (report.json says which is which)
PROVENANCE_OUTPUTS = {
    "completed.laz": "restored points have the LAS synthetic classification bit and the extra "
                     "dimension synthesised=1 (filter: Classification flags, synthetic = 0 keeps "
                     "the evidence)",
    "completed.copc.laz": "the same points as completed.laz, indexed (COPC: the web viewer "
                          "streams it coarse levels first); restored points have the LAS "
                          "synthetic classification bit",
    "completed.ply": "per-point property synthesised (1 = restored)",
    "mesh.ply": "per-vertex property synthesised (1 = restored), true colours",
    "mesh.glb": "true colours; vertex attribute _SYNTHESISED (1.0 = restored)",
    "mesh_provenance.glb": "provenance colours: light grey = observed, orange = restored; "
                           "vertex attribute _SYNTHESISED",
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
    from pirqa.io.copc import index_copc

    t_write = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    write_cloud(out / "completed.ply", result.cloud)
    paths["completed.ply"] = out / "completed.ply"
    write_cloud(out / "completed.laz", result.cloud)
    paths["completed.laz"] = out / "completed.laz"
    # the viewer streams the result by octree levels, coarse first (range requests)
    index_copc(out / "completed.laz", out / "completed.copc.laz")
    paths["completed.copc.laz"] = out / "completed.copc.laz"
    if result.mesh is not None:
        write_mesh_ply(out / "mesh.ply", result.mesh)
        write_glb(out / "mesh.glb", result.mesh)
        write_glb(out / "mesh_provenance.glb", result.mesh, provenance=True)
        paths["mesh.ply"], paths["mesh.glb"] = out / "mesh.ply", out / "mesh.glb"
        paths["mesh_provenance.glb"] = out / "mesh_provenance.glb"
    save_mcop(out / "input.mcop.npz", result.image_in)
    save_mcop(out / "output.mcop.npz", result.image_out)
    paths["input.mcop.npz"], paths["output.mcop.npz"] = (out / "input.mcop.npz",
                                                          out / "output.mcop.npz")
    for name, image in (("input", result.image_in), ("output", result.image_out)):
        for path in write_previews(image, out / "previews", prefix=f"{name}_"):
            paths[f"previews/{path.name}"] = path
    Image.fromarray(before_after_picture(result.image_in, result.image_out)).save(
        out / "before_after.png", compress_level=PNG_LEVEL)
    paths["before_after.png"] = out / "before_after.png"
    method = result.stats.get("method", "model")
    learned = method == "model"
    # everything above this line (the report itself is the last and smallest file)
    timings = {**result.stats.get("timings_s", {}),
               "write": round(time.perf_counter() - t_write, 3)}
    report = {"model": model if learned else "", "model_ref": model_ref if learned else "",
              "crs": result.cloud.crs, **result.stats, "timings_s": timings,
              "peak_rss_mb": peak_rss_mb(),
              "provenance": "points and mesh vertices with synthesised=1 were restored by "
                            f"{'the model' if learned else method}; they are not evidence",
              "outputs": PROVENANCE_OUTPUTS if result.mesh is not None else {
                  k: v for k, v in PROVENANCE_OUTPUTS.items() if not k.startswith("mesh")}}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    paths["report.json"] = out / "report.json"
    return paths


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MiB (Linux reports KiB)."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def default_model_path() -> Path:
    """The shipped model: ``pirqa-tiny-course.pt``, a ``tiny-course`` generator (course
    quilting's colour, the depth residual of the ``tiny`` network trained on synthetic
    structures; see ``models/MODEL_CARD.md``)."""
    path = Path(__file__).parent / "models" / "pirqa-tiny-course.pt"
    if not path.exists():
        raise PirqaInputError(f"the shipped model is missing ({path}); pass --model CKPT")
    return path
