"""Deshadowing (paper §4.1): shadowed pixels are histogram-matched to nearby unshadowed
pixels of the same image, or masked out."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from pirqa.errors import PirqaInputError
from pirqa.mcop.image import DEPTH, McopImage


def match_histogram(values: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Map ``values`` so their distribution matches ``reference`` (1-D, quantile mapping)."""
    if len(values) == 0 or len(reference) == 0:
        return values
    ranks = np.argsort(np.argsort(values, kind="stable"), kind="stable")
    q = (ranks + 0.5) / len(values)
    return np.quantile(reference, q).astype(values.dtype)


def deshadow(image: McopImage, *, method: str = "match", shadow: np.ndarray | None = None,
             margin: int = 32) -> McopImage:
    """Return a copy with the shadowed pixels corrected.

    Parameters
    ----------
    image : McopImage
    method : {"match", "mask"}
        ``match``: each connected shadowed region's R, G, B are histogram-matched to the
        observed, unshadowed pixels within ``margin`` pixels of it. ``mask``: the region
        is marked missing (the inpainter fills it).
    shadow : (H, W) bool, optional
        The shadowed pixels; default the image's own ``shadow`` flags.
    """
    if method not in ("match", "mask"):
        raise PirqaInputError(f"unknown deshadow method {method!r}: use 'match' or 'mask'",
                              source="--deshadow")
    flags = image.shadow if shadow is None else np.asarray(shadow, dtype=bool)
    if flags is None or not flags.any():
        return image
    flags = flags & image.mask
    channels = image.channels.copy()
    mask = image.mask.copy()
    if method == "mask":
        mask[flags] = False
        channels[:3][:, flags] = 0.0
        channels[DEPTH][flags] = np.inf
        return dataclasses.replace(image, channels=channels, mask=mask,
                                   shadow=np.zeros_like(flags))
    labels, n = ndimage.label(flags)
    for region, box in enumerate(ndimage.find_objects(labels), start=1):
        r0, r1 = max(0, box[0].start - margin), min(image.height, box[0].stop + margin)
        c0, c1 = max(0, box[1].start - margin), min(image.width, box[1].stop + margin)
        here = labels[r0:r1, c0:c1] == region
        ref = mask[r0:r1, c0:c1] & ~flags[r0:r1, c0:c1]
        if ref.sum() < 16:
            continue  # nothing unshadowed nearby to learn the light from
        for ch in range(3):
            window = channels[ch, r0:r1, c0:c1]
            window[here] = match_histogram(window[here], window[ref])
    return dataclasses.replace(image, channels=channels, mask=mask,
                               shadow=np.zeros_like(flags))
