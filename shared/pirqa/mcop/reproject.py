"""Reprojection R: an MCOP image (observed or completed) -> coloured points, from the file alone."""

from __future__ import annotations

import numpy as np

from pirqa.cloud import PointCloud
from pirqa.mcop.camera import replay
from pirqa.mcop.image import DEPTH, ROT, McopImage


def reproject_arrays(image: McopImage, pixels: np.ndarray | None = None):
    """Local (x, y, z) of the selected pixels.

    Parameters
    ----------
    image : McopImage
    pixels : (H, W) bool, optional
        Which pixels to reproject; default the observed ones with finite depth.

    Returns
    -------
    xyz : (M, 3) float64 local coordinates
    rows, cols : (M,) int arrays
    """
    depth = image.channels[DEPTH].astype(np.float64)
    sel = image.mask if pixels is None else np.asarray(pixels, dtype=bool)
    sel = sel & np.isfinite(depth)
    pos_u, pos_v, view_u, view_v = replay(image.channels[ROT], image.start_u, image.pixel_size)
    rows, cols = np.nonzero(sel)
    d = depth[rows, cols]
    u = pos_u[rows, cols] + d * view_u[rows, cols]
    v = pos_v[rows, cols] + d * view_v[rows, cols]
    xy = image.centers[cols] + u[:, None] * image.normals[cols]
    z = image.ground[cols] + v
    return np.column_stack([xy, z]), rows, cols


def camera_positions(image: McopImage, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Local (x, y, z) of the slit camera that imaged each pixel ``(rows[k], cols[k])``."""
    pos_u, pos_v, _, _ = replay(image.channels[ROT], image.start_u, image.pixel_size)
    u, v = pos_u[rows, cols], pos_v[rows, cols]
    xy = image.centers[cols] + u[:, None] * image.normals[cols]
    return np.column_stack([xy, image.ground[cols] + v])


def reproject(image: McopImage, pixels: np.ndarray | None = None) -> PointCloud:
    """Map an MCOP image back to a coloured cloud in the original coordinates.

    The cloud carries the image's origin and CRS, and per-point ``row`` and ``col`` extras
    (which pixel each point came from).
    """
    xyz, rows, cols = reproject_arrays(image, pixels)
    colors = np.clip(image.channels[0:3][:, rows, cols].T, 0.0, 1.0)
    return PointCloud(xyz=xyz.astype(np.float32), origin=np.asarray(image.origin), colors=colors,
                      crs=image.crs, extra={"row": rows.astype(np.int32),
                                            "col": cols.astype(np.int32)})
