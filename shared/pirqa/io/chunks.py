"""Reading a whole cloud a chunk at a time, for what needs every point but not all at once.

:func:`open_chunks` gives a :class:`ChunkedCloud`: the cloud's bounds and a generator of
:class:`Chunk` (world coordinates in float64 and colours 0..1), so that a survey of any size
is summarised (the top-down preview of an upload) in memory that does not grow with it.
Binary PLY is memory-mapped, LAS/LAZ decoded ``chunk_points`` at a time, text read a block
of lines at a time. A COPC file gives only its coarse octree levels, down to the level whose
point spacing reaches the caller's ``resolution``: a preview reads a few levels, not the
survey.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._common import fail, file_size


@dataclass(frozen=True)
class Chunk:
    """Points of a cloud: ``world`` (n, 3) float64 in its CRS, ``colors`` (n, 3) float32 0..1
    or None."""

    world: np.ndarray
    colors: np.ndarray | None


@dataclass(frozen=True)
class ChunkedCloud:
    """A cloud read chunk by chunk: its bounds (x, y, z minimum and maximum, world units), the
    point count the file declares (for COPC: the count of the whole survey), its CRS, and
    ``chunks()`` that yields every point once (COPC: the coarse levels)."""

    lo: np.ndarray
    hi: np.ndarray
    count: int
    crs: str | None
    has_colors: bool
    chunks: Callable[[], Iterator[Chunk]]


def open_chunks(path: str | os.PathLike, *, chunk_points: int = 1_000_000,
                resolution: float | None = None, name: str | None = None) -> ChunkedCloud:
    """Open ``path`` (PLY, LAS/LAZ, COPC, XYZ text) for reading chunk by chunk.

    ``resolution`` (world units) lets a COPC file stop at the octree level whose spacing is
    finer than it. Raises :class:`pirqa.errors.CloudReadError` naming the file (as ``name``)
    for anything that is not a readable cloud.
    """
    from . import SUPPORTED_EXTENSIONS, _extension

    chunk_points = max(int(chunk_points), 1)
    name = name or str(path)
    size = file_size(path)
    with open(path, "rb") as f:
        head = f.read(512)
    ext = _extension(path)
    if head.startswith(b"LASF"):
        from .copc import is_copc_head

        with open(path, "rb") as f:
            if is_copc_head(f.read(430)):
                return _open_copc(lambda: path, name, resolution)
        return _open_las(path, name, chunk_points)
    if head.startswith((b"ply\n", b"ply\r\n")):
        return _open_ply(path, name, chunk_points, size)
    if ext in (".xyz", ".txt", ".xyzrgb"):
        return _open_xyz(path, name, chunk_points, size)
    if ext in (".las", ".laz"):
        raise fail(name, "not a LAS/LAZ file (it does not start with 'LASF')")
    if ext == ".ply":
        raise fail(name, "not a PLY file (it does not start with 'ply')")
    raise fail(name, f"not a point cloud Pirqa reads (supported: "
                     f"{', '.join(SUPPORTED_EXTENSIONS)}; a PLY starts with 'ply', a LAS/LAZ "
                     f"with 'LASF')")


def _finite_bounds(name: str, chunks: Iterator[Chunk]) -> tuple[np.ndarray, np.ndarray, int]:
    lo, hi, n = np.full(3, np.inf), np.full(3, -np.inf), 0
    for chunk in chunks:
        ok = np.isfinite(chunk.world).all(axis=1)
        if not ok.all():
            raise fail(name, f"{int((~ok).sum()):,} points have non-finite coordinates")
        if len(chunk.world):
            np.minimum(lo, chunk.world.min(axis=0), out=lo)
            np.maximum(hi, chunk.world.max(axis=0), out=hi)
        n += len(chunk.world)
    if n == 0:
        raise fail(name, "the file holds no points")
    return lo, hi, n


# ---------------------------------------------------------------------------------------------
# LAS / LAZ and COPC


def _las_colors(points, dims: list[str], full_scale: list[float]) -> np.ndarray | None:
    if not all(c in dims for c in ("red", "green", "blue")):
        return None
    rgb = np.stack([np.asarray(points[c], dtype=np.float32) for c in ("red", "green", "blue")],
                   axis=1)
    if not full_scale:  # 8-bit values stored in 16-bit fields are common: decide once
        full_scale.append(255.0 if float(rgb.max(initial=0)) <= 255.0 else 65535.0)
    return np.clip(rgb / np.float32(full_scale[0]), 0, 1)


def _las_world(points, header) -> np.ndarray:
    scale = np.asarray(header.scales, dtype=np.float64)
    offset = np.asarray(header.offsets, dtype=np.float64)
    ints = np.stack([np.asarray(points[c], dtype=np.float64) for c in ("X", "Y", "Z")], axis=1)
    ints *= scale
    ints += offset
    return ints


def _open_las(path, name: str, chunk_points: int) -> ChunkedCloud:
    import laspy

    from .las import (
        _PARSE_ERRORS,
        LAZ_BACKEND,
        _check_declared_count,
        _check_layout,
        _chunks,
        _read_crs,
        _short,
    )

    size = file_size(path)
    read_evlrs = _check_layout(path, size)
    try:
        with laspy.open(path, laz_backend=LAZ_BACKEND, read_evlrs=read_evlrs) as reader:
            header = reader.header
            n = int(header.point_count)
            if n == 0:
                raise fail(name, "the file holds no points (its header declares 0)")
            _check_declared_count(name, header, n, size)
            crs = _read_crs(name, header)
            dims = list(header.point_format.dimension_names)
    except _PARSE_ERRORS as exc:
        raise fail(name, f"not a readable LAS/LAZ file ({type(exc).__name__}: "
                         f"{_short(exc)})") from None
    lo, hi = np.asarray(header.mins, dtype=np.float64), np.asarray(header.maxs, dtype=np.float64)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi >= lo).all()):
        raise fail(name, f"the LAS header's bounds are not usable ({lo.tolist()} .. "
                         f"{hi.tolist()})")

    def chunks() -> Iterator[Chunk]:
        scale: list[float] = []
        try:
            with laspy.open(path, laz_backend=LAZ_BACKEND, read_evlrs=read_evlrs) as reader:
                for points in _chunks(reader, n, chunk_points):
                    yield Chunk(_las_world(points, reader.header),
                                _las_colors(points, dims, scale))
        except _PARSE_ERRORS as exc:
            raise fail(name, f"not a readable LAS/LAZ file ({type(exc).__name__}: "
                             f"{_short(exc)})") from None

    return ChunkedCloud(lo=lo, hi=hi, count=n, crs=crs, has_colors="red" in dims,
                        chunks=chunks)


def _open_copc(opener: Callable[[], Any], name: str, resolution: float | None) -> ChunkedCloud:
    """A COPC file (``opener()`` gives its path, or a fresh seekable file object each call):
    its levels, coarse first, down to the one whose spacing is finer than ``resolution`` (all
    of them without)."""
    import laspy

    from .copc import _PARSE_ERRORS, _check_hierarchy, _copc_crs

    broken = ("not a readable COPC file: its header or hierarchy is broken ({}); index the "
              "survey again with `pirqa index`")

    def open_reader():
        source = opener()
        if isinstance(source, str | os.PathLike):
            size = file_size(source)
            source = str(source)
        else:
            size = source.seek(0, os.SEEK_END)
            source.seek(0)
        try:
            return laspy.CopcReader.open(source), size
        except _PARSE_ERRORS as exc:
            raise fail(name, broken.format(f"{type(exc).__name__}: {exc}")) from None

    reader, size = open_reader()
    with reader:
        header = reader.header
        _check_hierarchy(name, reader, header, size)
        crs = _copc_crs(name, reader.source, header)
        spacing = float(reader.copc_info.spacing)
        deepest = max((k.level for k in reader.root_page.entries), default=0)
    levels = deepest + 1
    lo = np.asarray(header.mins, dtype=np.float64)
    hi = np.asarray(header.maxs, dtype=np.float64)
    if resolution is not None and resolution > 0 and spacing > 0:
        # level k has a point every spacing / 2^k; stop at the first one finer than asked
        levels = min(levels, max(1, int(np.ceil(np.log2(max(spacing / resolution, 1)))) + 1))
    dims = list(header.point_format.dimension_names)

    def chunks() -> Iterator[Chunk]:
        scale: list[float] = []
        copc, _ = open_reader()
        with copc:
            for level in range(levels):
                try:
                    points = copc.query(level=level)
                except _PARSE_ERRORS as exc:
                    raise fail(name, broken.format(f"{type(exc).__name__}: {exc}")) from None
                if len(points):
                    yield Chunk(_las_world(points, copc.header), _las_colors(points, dims, scale))

    return ChunkedCloud(lo=lo, hi=hi, count=int(header.point_count), crs=crs,
                        has_colors="red" in dims, chunks=chunks)


def open_copc_chunks(opener: Callable[[], Any], *,
                     resolution: float | Callable[[Any, Any], float] | None = None,
                     name: str | None = None) -> ChunkedCloud:
    """:func:`open_chunks` for a COPC file that ``opener()`` opens afresh each time (e.g. a
    :class:`pirqa.storage.RangedObject`, whose reads are range requests): with
    ``resolution``, only the coarse levels' nodes are fetched. ``resolution`` may also be a
    callable of the survey's (lo, hi) bounds, so that one opening sizes it."""
    if callable(resolution):
        probe = _open_copc(opener, name or "<object>", None)
        resolution = resolution(probe.lo, probe.hi)
    return _open_copc(opener, name or "<object>", resolution)


# ---------------------------------------------------------------------------------------------
# PLY and text


def _open_ply(path, name: str, chunk_points: int, size: int) -> ChunkedCloud:
    from .ply import _color_full_scale, _color_names, _open_header, _vertex_offset

    header, vertex, before, _ = _open_header(path, None)
    names = [p for p, _kind in vertex.props]
    for axis in ("x", "y", "z"):
        if axis not in names:
            raise fail(name, f"the PLY vertex element has no {axis!r} property")
    color_names = _color_names(names)
    kinds = dict(vertex.props)

    if header.fmt == "ascii":
        columns = {p: i for i, p in enumerate(names)}

        def tables() -> Iterator[np.ndarray]:
            with open(path, "rb") as raw:
                raw.seek(header.data_start)
                lines = (line.decode("ascii", "replace") for line in raw)
                skip = sum(e.count for e in before)
                for _ in itertools.islice(lines, skip):
                    pass
                left = vertex.count
                while left > 0:
                    block = list(itertools.islice(lines, min(chunk_points, left)))
                    if not block:
                        raise fail(name, f"truncated: the file ends {left:,} vertices early")
                    try:
                        values = np.loadtxt(block, dtype=np.float64, ndmin=2, comments=None)
                    except ValueError as exc:
                        raise fail(name, f"PLY ASCII vertex data is malformed ({exc})") from None
                    if values.shape[1] != len(names):
                        raise fail(name, f"PLY ASCII vertex lines must hold {len(names)} "
                                         f"values each, found {values.shape[1]}")
                    left -= len(values)
                    yield values

        def pick(table, prop):
            return table[:, columns[prop]]
    else:
        offset = _vertex_offset(name, header, vertex, before, size)
        dtype = vertex.dtype(header.endian)

        def tables() -> Iterator[np.ndarray]:
            table = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(vertex.count,))
            for a in range(0, vertex.count, chunk_points):
                yield table[a:a + chunk_points]

        def pick(table, prop):
            return table[prop]

    def raw_chunks(full_scale: list[float]) -> Iterator[Chunk]:
        for table in tables():
            world = np.stack([np.asarray(pick(table, a), dtype=np.float64)
                              for a in ("x", "y", "z")], axis=1)
            colors = None
            if color_names is not None:
                colors = np.stack([np.asarray(pick(table, c), dtype=np.float32)
                                   for c in color_names], axis=1)
                if not full_scale:
                    full_scale.append(_color_full_scale(kinds[color_names[0]],
                                                        float(colors.max(initial=0))))
                colors = np.clip(colors / np.float32(full_scale[0]), 0, 1)
            yield Chunk(world, colors)

    lo, hi, n = _finite_bounds(name, raw_chunks([]))
    return ChunkedCloud(lo=lo, hi=hi, count=n, crs=header.crs,
                        has_colors=color_names is not None, chunks=lambda: raw_chunks([]))


def _open_xyz(path, name: str, chunk_points: int, size: int) -> ChunkedCloud:
    from .xyz import _PROBE, _sniff

    with open(path, "rb") as f:
        head = f.read(min(size, _PROBE))
    delimiter, crs = _sniff(name, head)

    def raw_chunks(full_scale: list[float]) -> Iterator[Chunk]:
        with open(path, encoding="utf-8", errors="strict") as f:
            rows = (line for line in f if line.strip() and not line.lstrip().startswith("#"))
            width = None
            while True:
                try:
                    block = list(itertools.islice(rows, chunk_points))
                except UnicodeDecodeError:
                    raise fail(name, "not a text point file (it is not UTF-8 text)") from None
                if not block:
                    return
                try:
                    values = np.loadtxt(block, dtype=np.float64, delimiter=delimiter, ndmin=2)
                except ValueError as exc:
                    raise fail(name, f"malformed text cloud ({exc}); expect 3 (x y z) or 6 "
                                     f"(x y z r g b) numbers per line") from None
                if values.shape[1] not in (3, 6) or width not in (None, values.shape[1]):
                    raise fail(name, f"text clouds need 3 (x y z) or 6 (x y z r g b) columns "
                                     f"on every line, this one has {values.shape[1]}")
                width = values.shape[1]
                colors = None
                if width == 6:
                    colors = values[:, 3:6].astype(np.float32)
                    if not full_scale:
                        top = float(colors.max(initial=0))
                        full_scale.append(1.0 if top <= 1.0 else 255.0 if top <= 255.0
                                          else 65535.0)
                    colors = np.clip(colors / np.float32(full_scale[0]), 0, 1)
                yield Chunk(np.ascontiguousarray(values[:, :3]), colors)

    lo, hi, n = _finite_bounds(name, raw_chunks([]))
    first = next(raw_chunks([]))
    return ChunkedCloud(lo=lo, hi=hi, count=n, crs=crs, has_colors=first.colors is not None,
                        chunks=lambda: raw_chunks([]))
