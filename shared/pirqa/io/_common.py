"""Checks and conversions shared by the format readers and writers.

Every reader ends in :func:`finish`: it turns float64 world coordinates into a
:class:`~pirqa.cloud.PointCloud` (float32 around a local origin) after refusing empty,
non-finite and absurd input with a :class:`~pirqa.errors.CloudReadError` that names the file.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError

# |coordinate| beyond this is no metre in any projected, geographic or geocentric CRS
ABSURD_COORDINATE = 1e8
# per-point flags that readers hand back as bool (formats store them as bytes)
BOOL_FLAGS = ("shadow",)
# the prefix of the comment line that carries the CRS in the text formats (PLY, XYZ)
CRS_COMMENT = "crs "


def fail(path: str | os.PathLike, reason: str) -> CloudReadError:
    """Return the error to raise for an unreadable cloud ``path`` (one sentence ``reason``)."""
    return CloudReadError(reason, source=str(path))


def file_size(path: str | os.PathLike) -> int:
    """Return the size of ``path`` in bytes, refusing missing, non-regular and empty files."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise fail(path, "file not found") from None
    except OSError as exc:
        raise fail(path, f"cannot read the file ({exc.strerror or exc})") from None
    if not p.is_file():
        raise fail(path, "not a regular file")
    if st.st_size == 0:
        raise fail(path, "empty file (0 bytes): it holds no points")
    return st.st_size


def memory_bytes() -> int:
    """Return the machine's physical memory in bytes (a bound on what a header may ask for)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # not on Linux: assume a large machine
        return 1 << 40


def check_fits_memory(path, n_points: int, bytes_per_point: int) -> None:
    """Refuse a declared point count whose arrays could not fit in this machine's memory."""
    need = n_points * bytes_per_point
    have = memory_bytes()
    if need > have:
        raise fail(path, f"header declares {n_points:,} points, which would need "
                         f"{need / 2**30:,.1f} GiB, more than this machine's "
                         f"{have / 2**30:,.1f} GiB; the header is corrupt or the file must "
                         f"be split")


# what one point of a read cloud weighs at least: float32 xyz and float32 colours
BUDGET_BYTES_PER_POINT = 24


def check_point_budget(path, n_points: int, max_points: int | None, *,
                       what: str = "header declares") -> None:
    """Refuse a cloud of more than ``max_points`` points before anything is allocated.

    Readers call it with the count their file's header declares (a LAZ file of 20 M identical
    points takes 236 KB on disk and gigabytes once decoded), so a job's memory follows the
    budget, not the file's size on disk. ``None``: no budget.
    """
    if max_points is None or n_points <= max_points:
        return
    need = n_points * BUDGET_BYTES_PER_POINT
    raise fail(path, f"{what} {n_points:,} points (at least {need / 2**20:,.0f} MiB once "
                     f"decoded), more than the budget of {max_points:,} points a job may read; "
                     f"crop the cloud to the structure, or ask an operator to raise the budget "
                     f"(PIRQA_MAX_JOB_POINTS, or the team's quota_job_points)")


def count_nonfinite(values: np.ndarray) -> int:
    """Return the number of rows of ``values`` (N, k) holding a NaN or an infinity."""
    return int(np.count_nonzero(~np.isfinite(values).all(axis=1)))


def check_coordinates(path, n_bad: int, n: int, lo: np.ndarray, hi: np.ndarray) -> None:
    """Refuse clouds with non-finite points or coordinates no CRS can hold.

    ``n_bad`` is the number of points with a NaN/inf coordinate, ``lo``/``hi`` the
    per-axis bounds of the finite ones.
    """
    if n_bad:
        raise fail(path, f"{n_bad:,} of {n:,} points have NaN or infinite coordinates; "
                         f"clean the file (remove or fix those points) and try again")
    worst = float(max(np.abs(lo).max(), np.abs(hi).max()))
    if worst > ABSURD_COORDINATE:
        raise fail(path, f"coordinates reach {worst:.3g}, which is not a position in metres or "
                         f"degrees; the file is corrupt or uses a unit Pirqa cannot read")


def choose_origin(lo: np.ndarray) -> np.ndarray:
    """The local origin for a cloud whose minimum corner is ``lo``: rounded down to a metre.

    The same rule as :meth:`PointCloud.from_world`, so every reader gives the same origin.
    """
    return np.floor(np.asarray(lo, dtype=np.float64))


def ints_to_local(path, ints: np.ndarray, scale: np.ndarray, offset: np.ndarray, *,
                  chunk_points: int = 2_000_000) -> tuple[np.ndarray, np.ndarray]:
    """LAS integer coordinates (N, 3) int32 -> (float32 local xyz, float64 origin), the xyz
    written in place over ``ints`` block by block (no (N, 3) float64 copy); the world
    coordinates are checked first."""
    lo = ints.min(axis=0) * scale + offset
    hi = ints.max(axis=0) * scale + offset
    check_coordinates(path, 0, len(ints), lo, hi)
    origin = choose_origin(lo)
    shift = offset - origin
    xyz = ints.view(np.float32)
    for a in range(0, len(ints), chunk_points):
        block = ints[a:a + chunk_points].astype(np.float64)  # a copy: safe to overwrite below
        block *= scale
        block += shift
        xyz[a:a + chunk_points] = block
    return xyz, origin


def finish(path, world: np.ndarray, *, colors: np.ndarray | None = None,
           extra: dict[str, np.ndarray] | None = None, crs: str | None = None,
           scale: np.ndarray | None = None, las_offset: np.ndarray | None = None) -> PointCloud:
    """Validate float64 world coordinates (N, 3) and build the cloud."""
    world = np.asarray(world, dtype=np.float64)
    n = len(world)
    if n == 0:
        raise fail(path, "the file holds no points")
    n_bad = count_nonfinite(world)
    finite = world if not n_bad else world[np.isfinite(world).all(axis=1)]
    lo = finite.min(axis=0) if len(finite) else np.zeros(3)
    hi = finite.max(axis=0) if len(finite) else np.zeros(3)
    check_coordinates(path, n_bad, n, lo, hi)
    if colors is not None:
        colors = check_colors(path, colors)
    origin = choose_origin(lo)
    world -= origin  # in place: the caller hands over its array
    return PointCloud(xyz=world, origin=origin, colors=colors, crs=crs, scale=scale,
                      las_offset=las_offset, extra=restore_flags(extra or {}))


def check_colors(path, colors: np.ndarray) -> np.ndarray:
    """Refuse non-finite colours; return them as float32 clipped to [0, 1]."""
    colors = np.asarray(colors, dtype=np.float32)
    n_bad = count_nonfinite(colors)
    if n_bad:
        raise fail(path, f"{n_bad:,} of {len(colors):,} points have NaN or infinite colours; "
                         f"clean the file and try again")
    return np.clip(colors, 0.0, 1.0, out=colors)


def colors_to_uint8(colors: np.ndarray) -> np.ndarray:
    """Float colours 0..1 -> uint8 0..255, rounded."""
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def restore_flags(extra: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Give the per-point flags that formats store as bytes (``shadow``) back as bool."""
    for name in BOOL_FLAGS:
        if name in extra and extra[name].dtype != np.bool_:
            extra[name] = np.asarray(extra[name]) != 0
    return extra


def crs_comment(crs: str | None) -> str | None:
    """The one-line comment that records ``crs`` in a text header, or None."""
    if not crs:
        return None
    return CRS_COMMENT + " ".join(str(crs).split())


def parse_crs_comment(text: str) -> str | None:
    """Return the CRS recorded by :func:`crs_comment` in a comment's text, else None."""
    text = text.strip()
    if text.startswith(CRS_COMMENT):
        value = text[len(CRS_COMMENT):].strip()
        return value or None
    return None
