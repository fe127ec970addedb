"""LAS and LAZ clouds through laspy (LAZ with the lazrs backend).

Reading keeps what a written-back file needs to overlay the source exactly: the scale, the
LAS offset and the CRS (WKT). Colours become 0..1 (16-bit; files whose colours never exceed
255 hold 8-bit values, a common writer habit, and are read as such). Every other dimension
(classification, intensity, GPS time, extra bytes...) goes to ``cloud.extra``. Points are
read ``chunk_points`` at a time into preallocated arrays: the integer coordinates are
collected in an int32 buffer that is then turned, in place and chunk by chunk, into the
float32 local coordinates, so the peak memory stays close to the output size.

Writing reuses the cloud's scale, offset and CRS when it has them (a cloud read from LAS
written back lands on the same integer grid), else a 1 mm scale and an offset at the
cloud's minimum corner. The point format is the smallest standard one that holds the
colours and the standard dimensions found in ``cloud.extra``; other extras become LAS
extra-byte dimensions. Files are LAS 1.4; ``.laz`` files are compressed.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import laspy
import lazrs
import numpy as np
import pyproj

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError, PirqaInputError

from ._common import (
    check_fits_memory,
    check_point_budget,
    fail,
    file_size,
    ints_to_local,
    restore_flags,
)

log = logging.getLogger(__name__)

# What laspy and lazrs raise on malformed bytes: the one place Pirqa turns a library's
# exceptions into its own error, because the bytes come from users.
_PARSE_ERRORS = (laspy.errors.LaspyException, lazrs.LazrsError, ValueError, EOFError, OSError,
                 IndexError, KeyError, ArithmeticError, MemoryError, struct.error)
# A LAZ point takes at least this fraction of a byte (1 M identical points: 0.007 B each).
_MIN_LAZ_BYTES_PER_POINT = 1e-3
_COORDS = ("X", "Y", "Z")
_RGB = ("red", "green", "blue")
_FORMATS = (0, 1, 2, 3, 6, 7, 8)  # the point formats Pirqa writes (no waveforms)
_INT32 = np.iinfo(np.int32)
# LAZ chunks decompress in parallel (lazrs' own threads) when lazrs has the parallel decoder
LAZ_BACKEND = (laspy.LazBackend.LazrsParallel if laspy.LazBackend.LazrsParallel.is_available()
               else laspy.LazBackend.Lazrs)


def _standard_dims() -> dict[int, set[str]]:
    return {fmt: set(laspy.PointFormat(fmt).dimension_names) for fmt in _FORMATS}


_DIMS_BY_FORMAT = _standard_dims()
_STANDARD = set().union(*_DIMS_BY_FORMAT.values()) - set(_COORDS) - set(_RGB)
SYNTHESISED = "synthesised"
# descriptions of the extra dimensions Pirqa writes (at most 32 bytes in the LAS record)
EXTRA_DESCRIPTIONS = {SYNTHESISED: "1 = restored by Pirqa, not seen"}


def read_las(path: str | os.PathLike, *, chunk_points: int = 1_000_000,
             max_points: int | None = None) -> PointCloud:
    """Read a LAS or LAZ file, keeping scale, offset, CRS, colours and other dimensions."""
    size = file_size(path)
    read_evlrs = _check_layout(path, size, max_points)
    try:
        with laspy.open(path, laz_backend=LAZ_BACKEND, read_evlrs=read_evlrs) as reader:
            return _read(path, reader, size, max(int(chunk_points), 1), max_points)
    except CloudReadError:
        raise
    except _PARSE_ERRORS as exc:
        raise fail(path, f"not a readable LAS/LAZ file ({type(exc).__name__}: "
                         f"{_short(exc)})") from None


def read_las_crs(path: str | os.PathLike) -> str | None:
    """The CRS of a LAS or LAZ file (WKT), from its header and (E)VLRs only."""
    read_evlrs = _check_layout(path, file_size(path))
    try:
        with laspy.open(path, laz_backend=LAZ_BACKEND, read_evlrs=read_evlrs) as reader:
            return _read_crs(path, reader.header)
    except _PARSE_ERRORS as exc:
        raise fail(path, f"not a readable LAS/LAZ file ({type(exc).__name__}: "
                         f"{_short(exc)})") from None


def _check_layout(path, size: int, max_points: int | None = None) -> bool:
    """Check the header's byte layout before laspy trusts it; return whether EVLRs are sane.

    laspy loops over the declared number of VLRs (up to 2^32) and reads each EVLR's
    declared length (up to 2^64) in one call, so a corrupt header could hang it or make it
    allocate without bound. VLRs must fit between the header and the points; EVLRs that
    do not fit the file are skipped (with a warning) rather than read.
    """
    with open(path, "rb") as f:
        head = f.read(375)
    if len(head) < 4 or head[:4] != b"LASF":
        raise fail(path, "not a LAS/LAZ file (it does not start with 'LASF')")
    if len(head) < 227:
        raise fail(path, f"truncated: a LAS header takes at least 227 bytes, the file has "
                         f"{size:,}")
    minor = head[25]
    header_size, points_at, n_vlrs = struct.unpack_from("<HII", head, 94)
    # the points budget, from the raw header before laspy or the LAZ decoder sees the file
    declared = struct.unpack_from("<I", head, 107)[0]
    if minor >= 4 and len(head) >= 255:
        declared = max(declared, struct.unpack_from("<Q", head, 247)[0])
    check_point_budget(path, declared, max_points)
    if points_at > size:
        raise fail(path, f"truncated: the header says the points start at byte {points_at:,} "
                         f"but the file is {size:,} bytes")
    if header_size > points_at:
        raise fail(path, f"corrupt LAS header: its size ({header_size:,} bytes) runs past the "
                         f"start of the points (byte {points_at:,})")
    if n_vlrs * 54 > points_at - header_size:
        raise fail(path, f"corrupt LAS header: it declares {n_vlrs:,} VLRs, which cannot fit "
                         f"in the {points_at - header_size:,} bytes before the points")
    if minor < 4 or header_size < 375 or len(head) < 375:
        return True
    first_evlr, n_evlrs = struct.unpack_from("<QI", head, 235)
    if n_evlrs == 0:
        return True
    ok = points_at <= first_evlr and n_evlrs * 60 <= size - first_evlr
    with open(path, "rb") as f:
        pos = first_evlr
        for _ in range(n_evlrs if ok else 0):
            f.seek(pos)
            record = f.read(60)
            if len(record) < 60:
                ok = False
                break
            pos += 60 + struct.unpack_from("<Q", record, 20)[0]
            if pos > size:
                ok = False
                break
    if not ok:
        log.warning("%s: ignoring %d extended VLRs that do not fit in the file", path, n_evlrs)
    return ok


def _short(exc: BaseException, limit: int = 200) -> str:
    text = " ".join(str(exc).split()) or "no detail"
    return text if len(text) <= limit else text[:limit] + "..."


def _read(path, reader: laspy.LasReader, size: int, chunk_points: int,
          max_points: int | None) -> PointCloud:
    header = reader.header
    n = int(header.point_count)
    scale = np.asarray(header.scales, dtype=np.float64)
    offset = np.asarray(header.offsets, dtype=np.float64)
    if not (np.isfinite(scale).all() and (scale > 0).all()):
        raise fail(path, f"LAS header has an invalid scale {scale.tolist()}: scales must be "
                         f"positive numbers")
    if not np.isfinite(offset).all():
        raise fail(path, f"LAS header has a non-finite offset {offset.tolist()}")
    if n == 0:
        raise fail(path, "the file holds no points (its header declares 0)")
    _check_declared_count(path, header, n, size)
    check_point_budget(path, n, max_points)
    dims = list(header.point_format.dimension_names)
    has_rgb = all(c in dims for c in _RGB)
    others = [d for d in dims if d not in _COORDS and d not in _RGB]
    per_point = 12 + (12 if has_rgb else 0) + sum(_dim_bytes(header, d) for d in others)
    check_fits_memory(path, n, per_point)

    ints = colors = None
    extra: dict[str, np.ndarray] = {}
    done = 0
    for chunk in _chunks(reader, n, chunk_points):
        m = len(chunk)
        if ints is None:  # allocate only once the first chunk has decoded
            ints = np.empty((n, 3), dtype=np.int32)  # becomes the float32 xyz, in place
            colors = np.empty((n, 3), dtype=np.float32) if has_rgb else None
        for k, name in enumerate(_COORDS):
            ints[done:done + m, k] = np.asarray(chunk[name])
        if colors is not None:
            for k, name in enumerate(_RGB):
                colors[done:done + m, k] = np.asarray(chunk[name])
        for name in others:
            values = np.asarray(chunk[name])
            columns = [values] if values.ndim == 1 else list(values.T)
            for j, col in enumerate(columns):
                key = name if values.ndim == 1 else f"{name}_{j}"
                if key not in extra:
                    extra[key] = np.empty(n, dtype=col.dtype)
                extra[key][done:done + m] = col
        done += m
    if done < n or ints is None:
        raise fail(path, f"truncated: header declares {n:,} points but the file holds {done:,}")

    xyz, origin = ints_to_local(path, ints, scale, offset, chunk_points=chunk_points)
    if colors is not None:
        top = float(colors.max())
        colors /= np.float32(255.0 if top <= 255.0 else 65535.0)
    return PointCloud(xyz=xyz, origin=origin, colors=colors, crs=_read_crs(path, header),
                      scale=scale, las_offset=offset, extra=restore_flags(extra))


def _chunks(reader: laspy.LasReader, n: int, chunk_points: int):
    """Yield the points in chunks; the first one small, so that a header whose count lies
    fails on a little decoding rather than on a large allocation."""
    size = min(chunk_points, 65_536)
    done = 0
    while done < n:
        chunk = reader.read_points(min(size, n - done))
        if len(chunk) == 0:
            return
        yield chunk
        done += len(chunk)
        size = chunk_points


def _check_declared_count(path, header: laspy.LasHeader, n: int, size: int) -> None:
    """Refuse a point count the file cannot hold, before anything is allocated."""
    room = max(size - int(header.offset_to_point_data), 0)
    if header.are_points_compressed:
        holds = int(room / _MIN_LAZ_BYTES_PER_POINT)
        if n > holds:
            raise fail(path, f"truncated or corrupt: header declares {n:,} points but "
                             f"{room:,} bytes of compressed data cannot hold more than "
                             f"{holds:,}")
    else:
        holds = room // max(header.point_format.size, 1)
        if n > holds:
            raise fail(path, f"truncated: header declares {n:,} points but the file holds "
                             f"{holds:,}")


def _dim_bytes(header: laspy.LasHeader, name: str) -> int:
    info = header.point_format.dimension_by_name(name)
    return max(1, -(-info.num_bits // 8)) * max(1, info.num_elements)


def _read_crs(path, header: laspy.LasHeader) -> str | None:
    """The CRS as WKT: the file's own WKT when it has one, else converted from GeoTIFF keys."""
    for vlr in header.vlrs:
        if isinstance(vlr, laspy.vlrs.known.WktCoordinateSystemVlr):
            wkt = (vlr.string or "").strip("\x00 \n")
            if wkt:
                try:
                    pyproj.CRS.from_wkt(wkt)
                    return wkt
                except pyproj.exceptions.CRSError:
                    break
    try:
        crs = header.parse_crs()
    except (pyproj.exceptions.CRSError, *_PARSE_ERRORS) as exc:
        log.warning("%s: ignoring a CRS that cannot be parsed (%s)", path, _short(exc))
        return None
    return None if crs is None else crs.to_wkt()


def write_las(path: str | os.PathLike, cloud: PointCloud, *,
              chunk_points: int = 1_000_000) -> None:
    """Write ``cloud`` as LAS 1.4 (``.laz``: compressed with lazrs).

    Provenance GIS tools can filter on: a point with ``synthesised`` set (restored, not
    observed) gets the LAS ``synthetic`` classification bit, on top of the bits the source
    gave its points, and ``synthesised`` itself is written as a described extra dimension.
    """
    n = len(cloud)
    if n == 0:
        raise PirqaInputError("cannot write an empty cloud to LAS", source=str(path))
    extra = {name: np.asarray(values) for name, values in cloud.extra.items()}
    if SYNTHESISED in extra:
        restored = extra[SYNTHESISED] != 0
        source_bits = extra.get("synthetic")
        extra["synthetic"] = (restored if source_bits is None
                              else restored | (np.asarray(source_bits) != 0)).astype(np.uint8)
    fmt = _choose_format(cloud.colors is not None, extra)
    header = laspy.LasHeader(point_format=fmt, version="1.4")
    extra_params = []
    for name, values in extra.items():
        if name in _DIMS_BY_FORMAT[fmt]:
            continue
        if values.ndim != 1:
            raise PirqaInputError(f"per-point attribute {name!r} must hold one value per point",
                                  source=name)
        if len(name.encode("utf-8")) > 32:
            raise PirqaInputError(f"per-point attribute name {name!r} is longer than the 32 "
                                  f"bytes a LAS extra dimension allows", source=name)
        dtype = np.dtype("u1") if values.dtype == np.bool_ else values.dtype.newbyteorder("=")
        if dtype.kind not in "iuf":
            raise PirqaInputError(f"per-point attribute {name!r} has type {values.dtype}, "
                                  f"which LAS cannot hold", source=name)
        extra_params.append(laspy.ExtraBytesParams(
            name=name, type=dtype, description=EXTRA_DESCRIPTIONS.get(name, "")))
    if extra_params:
        header.add_extra_dims(extra_params)

    lo = cloud.xyz.min(axis=0).astype(np.float64) + cloud.origin
    hi = cloud.xyz.max(axis=0).astype(np.float64) + cloud.origin
    scale, offset = _grid(cloud, lo, hi)
    header.scales = scale
    header.offsets = offset
    if cloud.crs:
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(_wkt1(path, cloud.crs)))
        header.global_encoding.wkt = True

    laz = Path(path).suffix.lower() == ".laz"
    with laspy.open(path, mode="w", header=header, do_compress=laz,
                    laz_backend=laspy.LazBackend.Lazrs if laz else None) as writer:
        for a in range(0, n, chunk_points):
            b = min(a + chunk_points, n)
            record = laspy.ScaleAwarePointRecord.zeros(b - a, header=header)
            world = cloud.xyz[a:b].astype(np.float64) + cloud.origin
            ints = np.round((world - offset) / scale).astype(np.int32)
            for k, name in enumerate(_COORDS):
                record[name] = ints[:, k]
            if cloud.colors is not None:
                rgb = np.round(np.clip(cloud.colors[a:b], 0.0, 1.0) * 65535.0).astype(np.uint16)
                for k, name in enumerate(_RGB):
                    record[name] = rgb[:, k]
            for name, values in extra.items():
                record[name] = values[a:b].astype(record[name].dtype, copy=False)
            writer.write_points(record)


def _wkt1(path, crs: str) -> str:
    """The CRS as the WKT that LAS 1.4 asks for: a source's own WKT verbatim, else WKT1."""
    try:
        parsed = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise PirqaInputError(f"the cloud's CRS cannot be written to LAS ({_short(exc)})",
                              source=str(path)) from None
    if crs.lstrip().upper().startswith(("PROJCS", "GEOGCS", "GEOCCS", "COMPD_CS", "VERT_CS")):
        return crs
    return parsed.to_wkt(version="WKT1_GDAL") or parsed.to_wkt()


def _choose_format(has_rgb: bool, extra: dict[str, np.ndarray]) -> int:
    """The smallest point format holding the colours and the standard dimensions in ``extra``."""
    wanted = {name for name in extra if name in _STANDARD}
    if has_rgb:
        wanted |= set(_RGB)
    big_class = "classification" in extra and len(extra["classification"]) and \
        int(np.max(extra["classification"])) > 31
    for fmt in _FORMATS:
        if big_class and fmt < 6:
            continue
        if wanted <= _DIMS_BY_FORMAT[fmt]:
            return fmt
    # the standard names come from more than one family (e.g. scan_angle_rank and nir):
    # the richest format, the rest as extra bytes
    return 8 if has_rgb else 6


def _grid(cloud: PointCloud, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scale and offset to write with: the cloud's own when its points fit them."""
    scale = np.asarray(cloud.scale if cloud.scale is not None else np.full(3, 0.001),
                       dtype=np.float64)
    if cloud.las_offset is not None and _fits(lo, hi, scale, cloud.las_offset):
        return scale, np.asarray(cloud.las_offset, dtype=np.float64)
    offset = np.floor(lo)
    if not _fits(lo, hi, scale, offset):
        raise PirqaInputError(f"the cloud spans {(hi - lo).max():,.0f} m, too much for LAS "
                              f"integers at a {scale.min()} m scale")
    return scale, offset


def _fits(lo, hi, scale, offset) -> bool:
    a = (np.asarray(lo) - offset) / scale
    b = (np.asarray(hi) - offset) / scale
    return bool((a >= _INT32.min).all() and (b <= _INT32.max).all())
