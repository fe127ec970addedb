"""The methods compared by the evaluation harness (paper §4.2, Tables 1 and 2).

Every method turns an incomplete MCOP image into predicted channels; the harness scores
them on the removed pixels only. Known pixels are always returned unchanged.

============  ================================================================================
key           method
============  ================================================================================
ours          MCOP + our completer: patch observation, projected D, ``L_sim``, ``L_reg``
no_sim        the ablation without ``L_sim``
ssii_patch    MCOP + SSII(Patch): patch observation, PatchGAN D, no ``L_sim``
ssii          MCOP + SSII: *our reading* -- SSII(Patch) with the masked full-crop observation
              instead of windows (the trainer has no separate SSII code)
uair          MCOP + UAIR: masked full-crop observation (``TrainConfig(observation="mask")``)
telea, ns     MCOP + OpenCV inpainting (Telea; Navier-Stokes), per channel, in float32
patchmatch    MCOP + PatchMatch (pypatchmatch): the exemplar baseline, patches copied from
              the observed pixels (colour and depth as two 8-bit images)
quilt         MCOP + course quilting (:mod:`pirqa.quilt`): colour blocks copied from the
              observed pixels of the same rows; depth by OpenCV Telea
point         Points: screened Poisson (Open3D) of the incomplete cloud, without MCOP; the
              mesh is sampled and z-buffered into the image's own MCOP camera for scoring
acl_spc, p2c  the paper's learned point baselines: not reimplemented (see ``NOT_RUN``)
============  ================================================================================

OpenCV: every channel (R, G, B, depth in metres) is inpainted separately as a 16-bit image
spanning that channel's observed range (a depth step of well under a millimetre). ``cv2.inpaint``
also takes float32 images, but its Telea filling oscillates wildly on values in 0..1 (checked on
OpenCV 5.1: errors above 1 on a linear ramp), so the 16-bit route is used. The rotation channel
is the guide and is kept. The inpainting mask is every unobserved pixel, so the
sources are the observed pixels only (never the erased values).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pirqa.errors import PirqaInputError
from pirqa.evaluation import (  # noqa: F401  (re-exported)
    EXEMPLAR,
    LEARNED,
    METHODS,
    OPENCV,
    POINT,
)
from pirqa.mcop.image import DEPTH, ROT, McopImage

NOT_RUN = {
    "acl_spc": "not reimplemented: ACL-SPC trains an adaptive closed-loop point network per "
               "category on a GPU; the CPU point baseline here is the Poisson one",
    "p2c": "not reimplemented: P2C's patch-based self-supervised point network needs a GPU "
           "and days of training; the CPU point baseline here is the Poisson one",
}
LABELS = {
    "acl_spc": "ACL-SPC", "p2c": "P2C", "point": "Points: screened Poisson (Open3D)",
    "telea": "MCOP+OpenCV Telea", "ns": "MCOP+OpenCV NS", "patchmatch": "MCOP+PatchMatch",
    "quilt": "MCOP+course quilting",
    "ssii": "MCOP+SSII",
    "uair": "MCOP+UAIR", "ssii_patch": "MCOP+SSII(Patch)", "no_sim": "Ours w/o L_sim",
    "ours": "Ours", "given": "Ours (given model)",
}
ROW_ORDER = ("acl_spc", "p2c", "point", "telea", "ns", "patchmatch", "quilt", "ssii", "uair",
             "ssii_patch", "no_sim", "ours", "given")


# ---------------------------------------------------------------------------------------------
# OpenCV
# ---------------------------------------------------------------------------------------------


def opencv_inpaint(channels: np.ndarray, mask: np.ndarray, *, method: str = "telea",
                   radius: float = 3.0) -> np.ndarray:
    """Fill every unobserved pixel with OpenCV's inpainting, channel by channel.

    Parameters
    ----------
    channels : (5, H, W) float array (MCOP units)
    mask : (H, W) bool, True where observed
    method : ``"telea"`` or ``"ns"``
    radius : float
        Neighbourhood radius in pixels.

    Returns
    -------
    (5, H, W) float32
        Observed pixels bit for bit; R, G, B clipped to 0..1 and depth >= 0 elsewhere;
        rotation unchanged.
    """
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise PirqaInputError(f"OpenCV baselines need opencv-python-headless ({exc})",
                              source="method") from None
    flags = {"telea": cv2.INPAINT_TELEA, "ns": cv2.INPAINT_NS}
    if method not in flags:
        raise PirqaInputError(f"unknown OpenCV method {method!r}", source="method")
    channels = np.asarray(channels, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    known = mask & np.isfinite(channels[DEPTH])
    if not known.any():
        raise PirqaInputError("nothing observed to inpaint from", source="mask")
    holes = (~known).astype(np.uint8)
    out = channels.copy()
    for c in range(DEPTH + 1):
        values = channels[c][known].astype(np.float64)
        lo, hi = float(values.min()), float(values.max())
        scale = 65535.0 / max(hi - lo, 1e-9)
        src = np.where(known, np.rint((channels[c] - lo) * scale), 0.0).astype(np.uint16)
        filled = cv2.inpaint(src, holes, radius, flags[method]).astype(np.float64) / scale + lo
        out[c] = np.where(known, channels[c], filled.astype(np.float32))
    out[:DEPTH] = np.where(known, out[:DEPTH], np.clip(out[:DEPTH], 0.0, 1.0))
    out[DEPTH] = np.where(known, out[DEPTH], np.maximum(out[DEPTH], 0.0))
    out[ROT] = channels[ROT]
    return out


# ---------------------------------------------------------------------------------------------
# PatchMatch
# ---------------------------------------------------------------------------------------------


def _patch_match():
    """pypatchmatch's module, or a clear error naming the fix."""
    try:
        from patchmatch import patch_match
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise PirqaInputError(f"the PatchMatch method needs pypatchmatch ({exc})",
                              source="method") from None
    if not patch_match.patchmatch_available:  # pragma: no cover - a broken install
        raise PirqaInputError("pypatchmatch is installed but its native library does not "
                              "load; reinstall it (pip install --force-reinstall pypatchmatch)",
                              source="method")
    return patch_match


def patchmatch_colour(rgb: np.ndarray, known: np.ndarray, *, patch_size: int = 3,
                      seed: int = 0) -> np.ndarray:
    """PatchMatch on colour alone: the pixels where ``known`` is False take patches copied
    from the known ones, as one 8-bit RGB image (quantised to 1/255).

    rgb : (3, H, W) float in 0..1 (NaN or anything where not known); known : (H, W) bool.
    Returns (3, H, W) float32: ``rgb`` bit for bit where known. Seeded: equal inputs give
    equal fills. The exemplar baseline's colour and the ``patchmatch`` fill a generator
    refines (:func:`pirqa.model.exemplar_fill`).
    """
    rgb = np.asarray(rgb, dtype=np.float32)
    known = np.asarray(known, dtype=bool)
    if known.all() or not known.any():
        return rgb.copy()
    patch_match = _patch_match()
    patch_match.set_random_seed(seed)
    src = np.rint(np.clip(np.nan_to_num(rgb), 0, 1) * 255).astype(np.uint8)
    src = np.where(known[None], src, 0).transpose(1, 2, 0)
    filled = patch_match.inpaint(np.ascontiguousarray(src), (~known).astype(np.uint8),
                                 patch_size=patch_size)
    return np.where(known[None], rgb, filled.transpose(2, 0, 1).astype(np.float32) / 255.0)


def patchmatch_inpaint(channels: np.ndarray, mask: np.ndarray, *, patch_size: int = 3,
                       seed: int = 0) -> np.ndarray:
    """Fill every unobserved pixel with PatchMatch (Barnes et al. 2009; ``pypatchmatch``).

    The exemplar baseline: holes are filled with patches copied from the observed pixels.
    The library takes 8-bit, 3-channel images, so colour is filled as one RGB image
    (quantised to 1/255) and depth as a second one, the depth spread over 0..255 between
    its observed 0.5 % and 99.5 % quantiles (steps of a millimetre or so on a wall's
    image); the two searches are separate, so a hole's colour and depth may come from
    different places.

    Parameters
    ----------
    channels : (5, H, W) float array (MCOP units)
    mask : (H, W) bool, True where observed
    patch_size : int
        Patch radius in pixels (patches of ``2 * patch_size + 1`` squared).
    seed : int
        Seed of the randomised search: equal inputs give equal results.

    Returns
    -------
    (5, H, W) float32
        Observed pixels bit for bit; R, G, B in 0..1 and depth >= 0 elsewhere; rotation
        unchanged.
    """
    patch_match = _patch_match()
    channels = np.asarray(channels, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    known = mask & np.isfinite(channels[DEPTH])
    if not known.any():
        raise PirqaInputError("nothing observed to inpaint from", source="mask")
    holes = (~known).astype(np.uint8)
    out = channels.copy()
    if holes.any():
        out[:DEPTH] = patchmatch_colour(channels[:DEPTH], known, patch_size=patch_size,
                                        seed=seed)
        lo, hi = (float(q) for q in np.quantile(channels[DEPTH][known], [0.005, 0.995]))
        scale = 255.0 / max(hi - lo, 1e-6)
        depth = np.where(known, np.rint((np.clip(channels[DEPTH], lo, hi) - lo) * scale), 0)
        depth = np.repeat(depth.astype(np.uint8)[..., None], 3, axis=2)
        filled = patch_match.inpaint(np.ascontiguousarray(depth), holes, patch_size=patch_size)
        depth = filled.astype(np.float64).mean(axis=2) / scale + lo
        out[DEPTH] = np.where(known, channels[DEPTH], np.maximum(depth, 0.0).astype(np.float32))
    out[ROT] = channels[ROT]
    return out


def quilt_inpaint(channels: np.ndarray, mask: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """Course quilting (:func:`pirqa.quilt.course_quilt`) on colour, OpenCV Telea on depth:
    every restored colour is a pixel of the same rows elsewhere on the structure.

    Parameters as in :func:`opencv_inpaint`; returns (5, H, W) float32, observed pixels bit for
    bit, the rotation channel unchanged.
    """
    from pirqa.quilt import course_quilt

    out = opencv_inpaint(channels, mask)
    known = np.asarray(mask, dtype=bool) & np.isfinite(np.asarray(channels)[DEPTH])
    rgb = np.clip(np.nan_to_num(np.asarray(channels, dtype=np.float32)[:DEPTH]), 0.0, 1.0)
    out[:DEPTH] = np.where(known, channels[:DEPTH], course_quilt(rgb, known, seed=seed))
    return out


CLASSICAL = (*OPENCV, *EXEMPLAR)  # the classical fills, as ``classical_inpaint`` names


def classical_inpaint(channels: np.ndarray, mask: np.ndarray, method: str) -> np.ndarray:
    """Fill every unobserved pixel with one of the classical methods (:data:`CLASSICAL`):
    OpenCV's Telea or Navier-Stokes (:func:`opencv_inpaint`), PatchMatch
    (:func:`patchmatch_inpaint`) or course quilting (:func:`quilt_inpaint`). Shapes as in
    those functions."""
    if method == "patchmatch":
        return patchmatch_inpaint(channels, mask)
    if method == "quilt":
        return quilt_inpaint(channels, mask)
    if method in OPENCV:
        return opencv_inpaint(channels, mask, method=method)
    raise PirqaInputError(f"unknown classical method {method!r}; use one of "
                          f"{', '.join(CLASSICAL)}", source="method")


# ---------------------------------------------------------------------------------------------
# Projecting free points with an image's own camera
# ---------------------------------------------------------------------------------------------


def image_camera(image: McopImage, *, corner_radius: float = 0.5):
    """Rebuild the MCOP camera of ``image`` from the file (footprint, ground, guide rows,
    turtle starts), so that other points can be z-buffered into the same pixels.

    Raises PirqaInputError when the rebuilt base curve does not match the image's columns
    (an image made with another corner radius).
    """
    from pirqa.mcop.footprint import base_curve, parse_footprint
    from pirqa.mcop.project import Camera, build_lookup

    if not image.footprint:
        raise PirqaInputError("the image carries no footprint; its camera cannot be rebuilt",
                              source="image")
    footprint = parse_footprint(image.footprint)
    curve = base_curve(footprint, np.asarray(image.origin)[:2], pixel_size=image.pixel_size,
                       corner_radius=corner_radius)
    w = curve.width
    if 2 * w != image.width or not np.allclose(curve.centers, image.centers[:w], atol=1e-6):
        raise PirqaInputError("the image's camera cannot be rebuilt from its footprint (its "
                              "columns do not match)", source="image")
    rot = image.channels[ROT]
    turn_rows = np.argmax(rot > 0, axis=0).astype(np.int64)  # the first turn of each column
    return Camera(lookup=build_lookup(curve), curve=curve,
                  ground=np.ascontiguousarray(image.ground[:w], dtype=np.float64),
                  guide=np.asarray(image.guide, dtype=np.float64), turn_rows=turn_rows,
                  start_u=np.asarray(image.start_u, dtype=np.float64), shape=image.turn,
                  pixel_size=image.pixel_size, height_px=image.height,
                  faces=tuple(image.meta.get("face_offsets_m", (0.0, 0.0))))


def project_into(image: McopImage, xyz: np.ndarray, colors: np.ndarray, camera=None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer points (local coordinates of ``image``) into ``image``'s pixels.

    Returns
    -------
    channels : (5, H, W) float32
        Colour and depth of the nearest point in each pixel (0 / +inf where none), the
        image's own rotation channel.
    hit : (H, W) bool
        Pixels some point fell into.
    """
    from pirqa.mcop.project import project_kernel

    camera = camera or image_camera(image)
    depth, index = project_kernel(np.ascontiguousarray(xyz, dtype=np.float32), camera)
    hit = index >= 0
    channels = np.zeros_like(image.channels)
    channels[:3][:, hit] = np.asarray(colors, dtype=np.float32)[index[hit]].T
    channels[DEPTH] = depth
    channels[ROT] = image.channels[ROT]
    return channels, hit


# ---------------------------------------------------------------------------------------------
# The point baseline
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoissonBaseline:
    """Screened Poisson surface completion of the incomplete cloud (no MCOP, no learning).

    The observed points (subsampled to ``max_points``) get PCA normals facing the cameras
    that saw them; Open3D's screened Poisson closes the holes; vertices with little support
    (``density_quantile``) or farther than ``max_gap`` from every input point are trimmed;
    the mesh is sampled at half a pixel and z-buffered into the image's camera.
    """

    depth: int = 8
    density_quantile: float = 0.02
    max_gap: float = 1.0  # metres: holes up to about twice this wide can be closed
    max_points: int = 60_000
    seed: int = 0

    def __call__(self, image: McopImage) -> tuple[np.ndarray, np.ndarray]:
        """Complete ``image`` (incomplete). Returns (channels (5, H, W), hit (H, W) bool)."""
        from pirqa.mcop.reproject import camera_positions, reproject_arrays
        from pirqa.mesh import estimate_normals, poisson_mesh

        xyz, rows, cols = reproject_arrays(image)
        rng = np.random.default_rng([self.seed, 11])
        if len(xyz) > self.max_points:
            keep = np.sort(rng.choice(len(xyz), self.max_points, replace=False))
            xyz, rows, cols = xyz[keep], rows[keep], cols[keep]
        colors = image.channels[:3][:, rows, cols].T.astype(np.float64)
        p = image.pixel_size
        normals = estimate_normals(xyz, camera_positions(image, rows, cols), radius=4 * p)
        mesh = poisson_mesh(xyz, normals, colors, np.zeros(len(xyz), np.uint8),
                            origin=image.origin, depth=self.depth,
                            density_quantile=self.density_quantile, max_gap=self.max_gap)
        points, point_colors = sample_mesh(mesh.vertices, mesh.faces, mesh.colors,
                                           spacing=p / 2, rng=rng)
        channels, hit = project_into(image, points, point_colors)
        known = image.mask
        channels = np.where(known[None], image.channels, channels)
        return channels.astype(np.float32), hit & ~known


def sample_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, *,
                spacing: float, rng: np.random.Generator, max_points: int = 4_000_000
                ) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh, about one per ``spacing^2``, with
    barycentric colours. Returns ``(N, 3)`` points and ``(N, 3)`` colours."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(min(max(area.sum() / spacing ** 2, 1), max_points))
    tri = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)  # (n, 3) barycentric
    corners = f[tri]
    points = np.einsum("nk,nkd->nd", w, v[corners])
    cols = np.einsum("nk,nkd->nd", w, np.asarray(colors, dtype=np.float64)[corners])
    return points, np.clip(cols, 0.0, 1.0)


__all__ = ["CLASSICAL", "EXEMPLAR", "LABELS", "LEARNED", "METHODS", "NOT_RUN", "OPENCV", "POINT",
           "ROW_ORDER", "classical_inpaint", "patchmatch_colour", "patchmatch_inpaint",
           "quilt_inpaint", "PoissonBaseline", "image_camera", "opencv_inpaint", "project_into",
           "sample_mesh"]
