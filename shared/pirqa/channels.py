"""The five MCOP channels as the networks see them, and their validation (no torch here).

The patch bank, the evaluation and the model share these, and only the model needs torch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pirqa.errors import PirqaInputError

N_CHANNELS = 5  # R, G, B, depth, rotation
DEPTH = 3
ROT = 4
MIN_DEPTH_STD = 0.01  # metres; a flat image must not blow up the standardisation


def check_channels_mask(channels: Any, mask: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validate an MCOP ``(5, H, W)`` channel array and its ``(H, W)`` mask."""
    channels = np.asarray(channels, dtype=np.float32)
    mask = np.asarray(mask)
    if channels.ndim != 3 or channels.shape[0] != N_CHANNELS:
        raise PirqaInputError(f"expected channels of shape (5, H, W), got {channels.shape}",
                              source="channels")
    if mask.shape != channels.shape[1:]:
        raise PirqaInputError(f"mask shape {mask.shape} does not match channels "
                              f"{channels.shape[1:]}", source="mask")
    if mask.dtype != np.bool_:
        raise PirqaInputError(f"mask must be boolean, got {mask.dtype}", source="mask")
    if not np.all(np.isfinite(channels[ROT])):
        raise PirqaInputError("the rotation channel must be finite everywhere (it comes from "
                              "the guide)", source="channels")
    return channels, mask
