"""The MCOP image and its self-contained file format.

An MCOP file is a compressed NumPy ``.npz``: the arrays below plus one JSON string ``meta``.
We chose npz over HDF5/zarr because it needs nothing beyond NumPy, streams from the object
store as one blob, compresses the large masked areas well, and every array keeps its dtype;
reprojection needs nothing but the file.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pirqa.errors import McopFileError
from pirqa.mcop.camera import TurnShape, rotation_channel, turn_rows_for_heights

FORMAT_VERSION = 1
CHANNELS = ("red", "green", "blue", "depth", "rotation")
RGB, DEPTH, ROT = slice(0, 3), 3, 4


@dataclass(frozen=True)
class PathLayout:
    """One camera path's columns in the image: ``[start, start + width)``."""

    name: str
    start: int
    width: int
    closed: bool

    @property
    def columns(self) -> slice:
        return slice(self.start, self.start + self.width)


@dataclass(frozen=True)
class McopImage:
    """A multi-center-of-projection image of one structure.

    Attributes
    ----------
    channels : (5, H, W) float32
        R, G, B in [0, 1]; depth in metres along the view ray (+inf where missing);
        rotation in radians (each column sums to pi).
    mask : (H, W) bool
        True where a point was observed.
    pixel_size : float
        Step of the turtle along its path, metres.
    column_spacing : float
        Spacing of the columns along the base curve (within 1 % of ``pixel_size``).
    centers, normals : (W, 2) float64
        Each column's base-curve point (local x, y) and the unit normal towards its camera.
    ground : (W,) float64
        Each column's ground height (local z).
    guide : (W,) float64
        Expected height above ground that placed each column's turn.
    start_u : (W,) float64
        The turtle's start offset from the base curve.
    turn : TurnShape
    paths : tuple of PathLayout
    origin : (3,) float64
        Local origin; world = local + origin.
    crs : str or None
    footprint : dict
        The GeoJSON footprint the image was made from.
    shadow : (H, W) bool or None
        Pixels whose point was flagged as shadowed.
    meta : dict
        Anything else worth keeping (source file, point counts, face offsets).
    """

    channels: np.ndarray
    mask: np.ndarray
    pixel_size: float
    column_spacing: float
    centers: np.ndarray
    normals: np.ndarray
    ground: np.ndarray
    guide: np.ndarray
    start_u: np.ndarray
    turn: TurnShape
    paths: tuple[PathLayout, ...]
    origin: np.ndarray
    crs: str | None = None
    footprint: dict = field(default_factory=dict)
    shadow: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.channels.shape[1])

    @property
    def width(self) -> int:
        return int(self.channels.shape[2])

    @property
    def rgb(self) -> np.ndarray:
        return self.channels[RGB]

    @property
    def depth(self) -> np.ndarray:
        return self.channels[DEPTH]

    @property
    def rotation(self) -> np.ndarray:
        return self.channels[ROT]

    def with_channels(self, channels: np.ndarray, mask: np.ndarray | None = None) -> McopImage:
        """Return a copy with new pixel content (e.g. an inpainted image), same camera."""
        channels = np.asarray(channels, dtype=np.float32)
        if channels.shape != self.channels.shape:
            raise McopFileError(f"channels must have shape {self.channels.shape}, "
                                f"got {channels.shape}")
        mask = self.mask if mask is None else np.asarray(mask, dtype=bool)
        return dataclasses.replace(self, channels=channels, mask=mask)

    def with_guide(self, heights) -> McopImage:
        """Return a copy whose rotation channel turns at new guide heights.

        ``heights`` is one number or a (W,) array of heights above ground. The depth and
        colour channels are unchanged: reprojecting the result moves the imaged top to the
        new height, which is how a user's target height reaches the inpainter.
        """
        heights = np.broadcast_to(np.asarray(heights, dtype=np.float64), (self.width,)).copy()
        rows = turn_rows_for_heights(heights, pixel_size=self.pixel_size,
                                     height_px=self.height, shape=self.turn)
        channels = self.channels.copy()
        channels[ROT] = rotation_channel(rows, height_px=self.height, shape=self.turn)
        return dataclasses.replace(self, channels=channels, guide=heights)

    # ------------------------------------------------------------------ file format

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        save_mcop(buf, self)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> McopImage:
        return load_mcop(io.BytesIO(data))


_ARRAYS = ("channels", "mask", "centers", "normals", "ground", "guide", "start_u", "origin")


def save_mcop(target, image: McopImage) -> None:
    """Write an MCOP image to a path or binary file object (``.npz``).

    The members are stored, not deflated: zlib on float channels saves little and costs
    seconds on a survey-sized image. :func:`load_mcop` reads both, so older compressed
    files still load.
    """
    meta = {
        "format": "pirqa-mcop",
        "version": FORMAT_VERSION,
        "channels": list(CHANNELS),
        "pixel_size": image.pixel_size,
        "column_spacing": image.column_spacing,
        "turn": dataclasses.asdict(image.turn),
        "paths": [dataclasses.asdict(p) for p in image.paths],
        "crs": image.crs,
        "footprint": image.footprint,
        "extra": image.meta,
    }
    arrays = {name: getattr(image, name) for name in _ARRAYS}
    if image.shadow is not None:
        arrays["shadow"] = image.shadow
    if isinstance(target, str | Path):
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
    np.savez(target, meta=np.array(json.dumps(meta)), **arrays)


def load_mcop(source) -> McopImage:
    """Read an MCOP file written by :func:`save_mcop`; raise McopFileError if it is not one."""
    name = str(source) if isinstance(source, str | Path) else "<bytes>"
    try:
        with np.load(source, allow_pickle=False) as data:
            if "meta" not in data:
                raise McopFileError("not a Pirqa MCOP file (no 'meta' entry)", source=name)
            meta = json.loads(str(data["meta"]))
            missing = [k for k in _ARRAYS if k not in data]
            if missing or meta.get("format") != "pirqa-mcop":
                raise McopFileError(f"not a complete Pirqa MCOP file (missing {missing})",
                                    source=name)
            arrays = {k: data[k] for k in _ARRAYS}
            shadow = data["shadow"] if "shadow" in data else None
    except FileNotFoundError:
        raise McopFileError("file not found", source=name) from None
    except (OSError, ValueError, zipfile.BadZipFile, json.JSONDecodeError, KeyError) as exc:
        raise McopFileError(f"cannot read the MCOP file ({exc})", source=name) from None
    if meta.get("version", 0) > FORMAT_VERSION:
        raise McopFileError(f"MCOP file version {meta['version']} is newer than this Pirqa "
                            f"understands ({FORMAT_VERSION}); upgrade Pirqa", source=name)
    channels = arrays["channels"]
    if channels.ndim != 3 or channels.shape[0] != len(CHANNELS):
        raise McopFileError(f"channels have shape {channels.shape}, expected (5, H, W)",
                            source=name)
    return McopImage(
        channels=channels.astype(np.float32, copy=False),
        mask=arrays["mask"].astype(bool, copy=False),
        pixel_size=float(meta["pixel_size"]),
        column_spacing=float(meta["column_spacing"]),
        centers=arrays["centers"], normals=arrays["normals"], ground=arrays["ground"],
        guide=arrays["guide"], start_u=arrays["start_u"],
        turn=TurnShape(**meta["turn"]),
        paths=tuple(PathLayout(**p) for p in meta["paths"]),
        origin=arrays["origin"], crs=meta.get("crs"), footprint=meta.get("footprint") or {},
        shadow=None if shadow is None else shadow.astype(bool), meta=meta.get("extra") or {},
    )
