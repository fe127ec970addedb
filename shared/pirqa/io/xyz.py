"""Plain text clouds: ``x y z`` or ``x y z r g b`` per line (``.xyz``, ``.txt``, ``.xyzrgb``).

Values are separated by whitespace or commas; lines starting with ``#`` are comments, and a
leading ``# crs ...`` comment carries the CRS. Colours are read as 0..1 when no value
exceeds 1, as 0..255 when none exceeds 255, else as 16-bit. Per-point extras have no place
in this format and are not written.
"""

from __future__ import annotations

import os

import numpy as np

from pirqa.cloud import PointCloud

from ._common import (
    check_point_budget,
    colors_to_uint8,
    crs_comment,
    fail,
    file_size,
    finish,
    parse_crs_comment,
)

_PROBE = 1 << 16  # bytes read to find the header comments and the separator


def _sniff(path, head: bytes) -> tuple[str | None, str | None]:
    """Return (delimiter, crs) from the first bytes of the file."""
    if b"\x00" in head:
        raise fail(path, "not a text point file (it holds binary bytes)")
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:  # not just a character cut at the end of the probe
            raise fail(path, "not a text point file (it is not UTF-8 text)") from None
        text = head[:exc.start].decode("utf-8")
    crs = None
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            crs = crs or parse_crs_comment(stripped[1:])
            continue
        return ("," if "," in stripped else None), crs
    return None, crs


def read_xyz(path: str | os.PathLike, *, chunk_points: int = 1_000_000,
             max_points: int | None = None) -> PointCloud:
    """Read a text cloud with 3 (x y z) or 6 (x y z r g b) columns.

    Text has no header to declare a count: the parser stops one line past ``max_points``."""
    del chunk_points  # NumPy's text parser reads the whole file at C speed
    size = file_size(path)
    with open(path, "rb") as f:
        head = f.read(min(size, _PROBE))
    delimiter, crs = _sniff(path, head)
    try:
        with open(path, encoding="utf-8") as f:
            values = np.loadtxt(f, dtype=np.float64, comments="#", delimiter=delimiter,
                                ndmin=2, max_rows=None if max_points is None else max_points + 1)
    except UnicodeDecodeError:
        raise fail(path, "not a text point file (it is not UTF-8 text)") from None
    except ValueError as exc:
        raise fail(path, f"malformed text cloud ({exc}); expect 3 (x y z) or 6 "
                         f"(x y z r g b) numbers per line") from None
    if values.size == 0:
        raise fail(path, "the file holds no points (only comments or blank lines)")
    check_point_budget(path, len(values), max_points, what="the file holds at least")
    if values.shape[1] not in (3, 6):
        raise fail(path, f"text clouds need 3 (x y z) or 6 (x y z r g b) columns, "
                         f"this one has {values.shape[1]}")
    colors = None
    if values.shape[1] == 6:
        colors = values[:, 3:6].astype(np.float32)
        finite = np.isfinite(colors)
        if (colors[finite] < 0).any():
            raise fail(path, "colours must not be negative")
        top = float(colors[finite].max()) if finite.any() else 0.0
        if top > 1.0:
            colors /= np.float32(255.0 if top <= 255.0 else 65535.0)
    world = np.ascontiguousarray(values[:, :3])
    del values
    return finish(path, world, colors=colors, crs=crs)


def write_xyz(path: str | os.PathLike, cloud: PointCloud, *,
              chunk_points: int = 1_000_000) -> None:
    """Write world coordinates (and 0..255 colours when the cloud has them) as text."""
    comment = crs_comment(cloud.crs)
    n = len(cloud)
    with open(path, "w", encoding="utf-8") as f:
        f.write("# written by pirqa: x y z" + (" r g b" if cloud.colors is not None else "")
                + "\n")
        if comment:
            f.write("# " + comment + "\n")
        for a in range(0, n, chunk_points):
            world = cloud.xyz[a:a + chunk_points].astype(np.float64) + cloud.origin
            if cloud.colors is None:
                np.savetxt(f, world, fmt="%.15g")
            else:
                rgb = colors_to_uint8(cloud.colors[a:a + chunk_points])
                np.savetxt(f, np.column_stack([world, rgb]),
                           fmt=["%.15g"] * 3 + ["%d"] * 3)
