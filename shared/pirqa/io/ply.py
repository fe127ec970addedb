"""PLY point clouds: binary (little and big endian) and ASCII, read with NumPy alone.

Reading keeps the ``vertex`` element: ``x, y, z`` (any numeric type), colours from
``red, green, blue`` (or ``diffuse_red``...; integers scaled by their type's range, floats
taken as 0..1 unless larger) and every other scalar vertex property in ``cloud.extra``.
Binary vertex data is memory-mapped and converted chunk by chunk, so the peak memory is
close to the output arrays. Writing produces binary little-endian PLY with double world
coordinates (float32 cannot hold UTM coordinates to the millimetre), uchar colours and the
extras; the CRS goes in a ``comment crs ...`` header line, which the reader picks up again.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import mmap
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from pirqa.cloud import PointCloud
from pirqa.errors import PirqaInputError

from ._common import (
    check_colors,
    check_coordinates,
    check_point_budget,
    choose_origin,
    colors_to_uint8,
    crs_comment,
    fail,
    file_size,
    memory_bytes,
    parse_crs_comment,
    restore_flags,
)

# PLY scalar types (both the classic and the sized names) -> NumPy kind and size
_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
# NumPy dtype -> PLY type name used when writing
_WRITE_TYPES = {
    np.dtype("i1"): "char", np.dtype("u1"): "uchar", np.dtype("i2"): "short",
    np.dtype("u2"): "ushort", np.dtype("i4"): "int", np.dtype("u4"): "uint",
    np.dtype("f4"): "float", np.dtype("f8"): "double",
}
_COLOR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"),
                ("r", "g", "b"))
_MAX_HEADER = 1 << 20  # a header longer than 1 MiB is not a PLY header
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy kind); kind "list" for list properties

    @property
    def has_lists(self) -> bool:
        return any(kind == "list" for _, kind in self.props)

    def dtype(self, endian: str) -> np.dtype:
        return np.dtype([(name, endian + kind) for name, kind in self.props])


@dataclass
class _Header:
    fmt: str  # "ascii", "binary_little_endian" or "binary_big_endian"
    elements: list[_Element]
    data_start: int
    crs: str | None

    @property
    def endian(self) -> str:
        """numpy's byte-order character of a binary PLY ("<" or ">")."""
        endian = _FORMATS[self.fmt]
        if endian is None:
            raise ValueError("an ASCII PLY has no byte order")
        return endian


def _parse_header(path, head: bytes) -> _Header:
    if head.split(b"\n", 1)[0].rstrip(b"\r") != b"ply":
        raise fail(path, "not a PLY file (its first line is not 'ply')")
    pos = 0
    end = -1
    while pos < len(head):
        nl = head.find(b"\n", pos)
        if nl < 0:
            break
        if head[pos:nl].strip() == b"end_header":
            end = nl + 1
            break
        pos = nl + 1
    if end < 0:
        raise fail(path, "PLY header has no 'end_header' line within its first 1 MiB: "
                         "the file is truncated or not a PLY file")
    try:
        text = head[:pos].decode("ascii")
    except UnicodeDecodeError:
        raise fail(path, "PLY header is not ASCII text: the file is corrupt") from None
    fmt = None
    crs = None
    elements: list[_Element] = []
    for number, raw in enumerate(text.splitlines()[1:], start=2):
        words = raw.split()
        if not words:
            continue
        key = words[0]
        if key in ("comment", "obj_info"):
            crs = crs or parse_crs_comment(raw.strip()[len(key):])
        elif key == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise fail(path, f"PLY header line {number}: unknown format {raw.strip()!r}; "
                                 f"expected ascii, binary_little_endian or binary_big_endian")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise fail(path, f"PLY header line {number}: malformed element line "
                                 f"{raw.strip()!r}")
            elements.append(_Element(words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise fail(path, f"PLY header line {number}: property before any element")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _TYPES or words[3] not in _TYPES:
                    raise fail(path, f"PLY header line {number}: unknown list type in "
                                     f"{raw.strip()!r}")
                elements[-1].props.append((words[4], "list"))
            elif len(words) == 3 and words[1] in _TYPES:
                if any(words[2] == name for name, _ in elements[-1].props):
                    raise fail(path, f"PLY header line {number}: property {words[2]!r} "
                                     f"appears twice")
                elements[-1].props.append((words[2], _TYPES[words[1]]))
            else:
                raise fail(path, f"PLY header line {number}: malformed property "
                                 f"{raw.strip()!r}")
        else:
            raise fail(path, f"PLY header line {number}: unknown keyword {key!r}")
    if fmt is None:
        raise fail(path, "PLY header has no 'format' line")
    return _Header(fmt, elements, end, crs)


def _find_vertex(path, header: _Header) -> tuple[_Element, list[_Element]]:
    for i, element in enumerate(header.elements):
        if element.name == "vertex":
            vertex, before = element, header.elements[:i]
            break
    else:
        raise fail(path, "PLY file has no 'vertex' element: it holds no points")
    names = [name for name, _ in vertex.props]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise fail(path, f"PLY vertex element has no {', '.join(missing)} property")
    if vertex.has_lists:
        raise fail(path, "PLY vertex element has list properties, which Pirqa does not read; "
                         "export the points with scalar properties only")
    if vertex.count == 0:
        raise fail(path, "PLY header declares 0 vertices: the file holds no points")
    return vertex, before


def _color_names(names: list[str]) -> tuple[str, str, str] | None:
    for triple in _COLOR_NAMES:
        if all(c in names for c in triple):
            return triple
    return None


def _color_full_scale(kind: str, top: float) -> float:
    """The value that means full intensity for colours of NumPy ``kind`` whose max is ``top``."""
    if kind in ("u1", "i1"):
        return 255.0
    if kind in ("u2", "i2"):
        return 65535.0
    if top <= 1.0 and kind.startswith("f"):
        return 1.0
    return 255.0 if top <= 255.0 else 65535.0


def read_ply(path: str | os.PathLike, *, chunk_points: int = 1_000_000,
             max_points: int | None = None) -> PointCloud:
    """Read the vertices of a PLY file (binary or ASCII) as a cloud.

    Binary files in the machine's byte order take the fast path: the file is memory-mapped,
    the ``x``/``y``/``z`` columns are read in place by two compiled passes (bounds, then
    float64 minus the local origin to float32), the colours by a third. Other files, and
    :func:`read_ply_reference`, take the NumPy path, which the tests hold as the reference.
    """
    header, vertex, before, size = _open_header(path, max_points)
    if header.fmt == "ascii":
        table = _read_ascii_vertices(path, header, vertex, before, size)
        if _native(table.dtype):
            return _to_cloud_fast(path, table, vertex, header.crs)
        return _to_cloud(path, table, vertex, header.crs, chunk_points)
    offset = _vertex_offset(path, header, vertex, before, size)
    dtype = vertex.dtype(header.endian)
    if not _native(dtype):
        table = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(vertex.count,))
        return _to_cloud(path, table, vertex, header.crs, chunk_points)
    with _mapped(path, offset + vertex.count * dtype.itemsize) as buffer:
        table = np.frombuffer(buffer, dtype=dtype, count=vertex.count, offset=offset)
        try:
            return _to_cloud_fast(path, table, vertex, header.crs)
        finally:
            del table  # the map closes only once no array points into it


def read_ply_reference(path: str | os.PathLike, *, chunk_points: int = 1_000_000,
                       max_points: int | None = None) -> PointCloud:
    """The NumPy reader (chunked, memory-mapped): the reference :func:`read_ply` is tested on."""
    header, vertex, before, size = _open_header(path, max_points)
    if header.fmt == "ascii":
        table = _read_ascii_vertices(path, header, vertex, before, size)
    else:
        table = _map_binary_vertices(path, header, vertex, before, size)
    return _to_cloud(path, table, vertex, header.crs, chunk_points)


def _open_header(path, max_points: int | None) -> tuple[_Header, _Element, list[_Element], int]:
    size = file_size(path)
    with open(path, "rb") as f:
        head = f.read(min(size, _MAX_HEADER))
    header = _parse_header(path, head)
    vertex, before = _find_vertex(path, header)
    check_point_budget(path, vertex.count, max_points)
    return header, vertex, before, size


def _native(dtype: np.dtype) -> bool:
    """Whether every field of a structured dtype is in the machine's byte order."""
    fields = dtype.fields
    return fields is not None and all(fields[name][0].isnative for name in dtype.names or ())


@contextlib.contextmanager
def _mapped(path, length: int):
    """The first ``length`` bytes of ``path``, memory-mapped read-only.

    Pages are faulted in with one call (``MAP_POPULATE``) when the mapping is under a
    quarter of the machine's memory: many times faster than one fault per page.
    """
    flags = mmap.MAP_SHARED
    if hasattr(mmap, "MAP_POPULATE") and length < memory_bytes() // 4:
        flags |= mmap.MAP_POPULATE
    with open(path, "rb") as f:
        buffer = mmap.mmap(f.fileno(), length, flags=flags, prot=mmap.PROT_READ)
    try:
        yield buffer
    finally:
        try:
            buffer.close()
        except BufferError:  # an error's traceback still holds a view: the GC closes it
            pass


def _vertex_offset(path, header: _Header, vertex: _Element, before: list[_Element],
                   size: int) -> int:
    """The byte offset of the vertex element, refusing files too short to hold it."""
    endian = header.endian
    offset = header.data_start
    for element in before:
        if element.has_lists:
            raise fail(path, f"PLY element {element.name!r} with list properties comes before "
                             f"the vertices, which Pirqa does not read; write the vertex "
                             f"element first")
        offset += element.count * element.dtype(endian).itemsize
    itemsize = vertex.dtype(endian).itemsize
    holds = max(size - offset, 0) // itemsize
    if holds < vertex.count:
        raise fail(path, f"truncated: header declares {vertex.count:,} vertices but the file "
                         f"holds {holds:,}")
    return offset


def _map_binary_vertices(path, header: _Header, vertex: _Element, before: list[_Element],
                         size: int) -> np.ndarray:
    offset = _vertex_offset(path, header, vertex, before, size)
    dtype = vertex.dtype(header.endian)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(vertex.count,))


def _read_ascii_vertices(path, header: _Header, vertex: _Element, before: list[_Element],
                         size: int) -> np.ndarray:
    n_props = len(vertex.props)
    # every value takes at least one character and one separator
    if vertex.count > (size - header.data_start) // (2 * n_props):
        raise fail(path, f"truncated: header declares {vertex.count:,} vertices but the file "
                         f"is only {size:,} bytes")
    out = np.empty(vertex.count, dtype=vertex.dtype("="))
    with open(path, "rb") as raw:
        raw.seek(header.data_start)
        text = io.TextIOWrapper(raw, encoding="ascii", errors="strict", newline=None)
        try:
            skip = sum(element.count for element in before)
            skipped = sum(1 for _ in itertools.islice(text, skip))
            if skipped < skip:
                raise fail(path, "truncated: the file ends before its vertex element")
            lines = list(itertools.islice(text, vertex.count))
        except UnicodeDecodeError:
            raise fail(path, "PLY ASCII data holds non-text bytes: the file is corrupt") from None
    if len(lines) < vertex.count:
        raise fail(path, f"truncated: header declares {vertex.count:,} vertices but the file "
                         f"holds {len(lines):,}")
    try:
        values = np.loadtxt(lines, dtype=np.float64, ndmin=2, comments=None)
    except ValueError as exc:
        raise fail(path, f"PLY ASCII vertex data is malformed ({exc})") from None
    if values.shape != (vertex.count, n_props):
        raise fail(path, f"PLY ASCII vertex lines must hold {n_props} values each, found "
                         f"{values.shape[1] if values.ndim == 2 else 0}")
    for k, (name, kind) in enumerate(vertex.props):
        column = values[:, k]
        if kind[0] in "iu":
            info = np.iinfo(kind)
            if (~np.isfinite(column)).any() or column.min() < info.min or column.max() > info.max:
                raise fail(path, f"PLY ASCII property {name!r} holds values outside its type "
                                 f"{kind}")
        out[name] = column
    return out


def _to_cloud(path, table: np.ndarray, vertex: _Element, crs: str | None,
              chunk_points: int) -> PointCloud:
    """Convert the vertex table (a memmap or an array) chunk by chunk."""
    n = len(table)
    chunk_points = max(int(chunk_points), 1)
    kinds = dict(vertex.props)
    # pass 1: bounds and non-finite count of the coordinates
    n_bad = 0
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for a in range(0, n, chunk_points):
        block = _xyz64(table[a:a + chunk_points])
        good = np.isfinite(block).all(axis=1)
        n_bad += int(np.count_nonzero(~good))
        if good.any():
            finite = block[good]
            lo = np.minimum(lo, finite.min(axis=0))
            hi = np.maximum(hi, finite.max(axis=0))
    check_coordinates(path, n_bad, n, lo, hi)
    origin = choose_origin(lo)
    # pass 2: local float32 coordinates, colours, extras
    xyz = np.empty((n, 3), dtype=np.float32)
    for a in range(0, n, chunk_points):
        xyz[a:a + chunk_points] = _xyz64(table[a:a + chunk_points]) - origin
    names = [name for name, _ in vertex.props]
    triple = _color_names(names)
    colors = None
    if triple is not None:
        colors = np.empty((n, 3), dtype=np.float32)
        for k, name in enumerate(triple):
            colors[:, k] = table[name]
        finite = np.isfinite(colors)
        top = float(colors[finite].max()) if finite.any() else 0.0
        colors /= np.float32(_color_full_scale(kinds[triple[0]], top))
        colors = check_colors(path, colors)
    skip = {"x", "y", "z", *(triple or ())}
    extra = {name: np.array(table[name], dtype=np.dtype(kinds[name]))
             for name in names if name not in skip}
    mapped = getattr(table, "_mmap", None) if isinstance(table, np.memmap) else None
    if mapped is not None:
        mapped.close()  # release the file now rather than at garbage collection
    return PointCloud(xyz=xyz, origin=origin, colors=colors, crs=crs, extra=restore_flags(extra))


def _to_cloud_fast(path, table: np.ndarray, vertex: _Element, crs: str | None) -> PointCloud:
    """:func:`_to_cloud` in compiled passes over the (native byte order) vertex table."""
    from pirqa.io import _kernels  # Numba loads only when a cloud is read

    n = len(table)
    kinds = dict(vertex.props)
    x, y, z = table["x"], table["y"], table["z"]
    lo, hi, n_bad = _kernels.xyz_bounds(x, y, z)
    check_coordinates(path, int(n_bad), n, lo, hi)
    origin = choose_origin(lo)
    xyz = np.empty((n, 3), dtype=np.float32)
    _kernels.local_xyz(x, y, z, origin, xyz)
    names = [name for name, _ in vertex.props]
    triple = _color_names(names)
    colors = None
    if triple is not None:
        kind = kinds[triple[0]]
        if all(kinds[c][0] in "iu" for c in triple) and \
                _color_full_scale(kind, 0.0) == _color_full_scale(kind, 1e9):
            colors = np.empty((n, 3), dtype=np.float32)
            _kernels.unit_colors(*(table[c] for c in triple),
                                 np.float32(_color_full_scale(kind, 0.0)), colors)
        else:  # float (or wide integer) colours: their range decides their scale
            colors = np.stack([table[c].astype(np.float32) for c in triple], axis=1)
            finite = np.isfinite(colors)
            top = float(colors[finite].max()) if finite.any() else 0.0
            colors /= np.float32(_color_full_scale(kind, top))
            colors = check_colors(path, colors)
    skip = {"x", "y", "z", *(triple or ())}
    extra = {name: np.array(table[name], dtype=np.dtype(kinds[name]))
             for name in names if name not in skip}
    return PointCloud(xyz=xyz, origin=origin, colors=colors, crs=crs, extra=restore_flags(extra))


def _xyz64(block: np.ndarray) -> np.ndarray:
    out = np.empty((len(block), 3), dtype=np.float64)
    for k, name in enumerate("xyz"):
        out[:, k] = block[name]
    return out


def _write_dtype(name: str, values: np.ndarray) -> np.dtype:
    """The PLY-representable dtype for an extra attribute."""
    if values.ndim != 1:
        raise PirqaInputError(f"per-point attribute {name!r} has shape {values.shape}; PLY "
                              f"holds only one value per point and property", source=name)
    dtype = values.dtype
    if dtype == np.bool_:
        return np.dtype("u1")
    if dtype.kind in "iu" and dtype.itemsize == 8:
        small = np.dtype(dtype.kind + "4")
        info = np.iinfo(small)
        if len(values) == 0 or (values.min() >= info.min and values.max() <= info.max):
            return small
        return np.dtype("f8")
    if dtype.newbyteorder("=") in _WRITE_TYPES:
        return dtype.newbyteorder("=")
    if dtype.kind == "f":
        return np.dtype("f8")
    raise PirqaInputError(f"per-point attribute {name!r} has type {dtype}, which PLY cannot "
                          f"hold", source=name)


def write_ply(path: str | os.PathLike, cloud: PointCloud, *, chunk_points: int = 1_000_000) -> None:
    """Write ``cloud`` as binary little-endian PLY (double xyz, uchar RGB, extras)."""
    taken = {"x", "y", "z"} | ({"red", "green", "blue"} if cloud.colors is not None else set())
    for name in cloud.extra:
        if not name or not name.isascii() or any(c.isspace() for c in name) or name in taken:
            raise PirqaInputError(f"per-point attribute name {name!r} cannot be a PLY property "
                                  f"name", source=name)
    fields: list[tuple[str, Any]] = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if cloud.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra_types = {name: _write_dtype(name, np.asarray(v)) for name, v in cloud.extra.items()}
    fields += [(name, dt.newbyteorder("<")) for name, dt in extra_types.items()]
    dtype = np.dtype(fields)
    lines = ["ply", "format binary_little_endian 1.0", "comment written by pirqa"]
    comment = crs_comment(cloud.crs)
    if comment:
        lines.append("comment " + comment)
    lines.append(f"element vertex {len(cloud)}")
    for name, kind in fields:
        lines.append(f"property {_WRITE_TYPES[np.dtype(kind).newbyteorder('=')]} {name}")
    lines.append("end_header")
    n = len(cloud)
    chunk_points = max(int(chunk_points), 1)
    with open(path, "wb") as f:
        f.write(("\n".join(lines) + "\n").encode("ascii"))
        for a in range(0, n, chunk_points):
            b = min(a + chunk_points, n)
            block = np.empty(b - a, dtype=dtype)
            world = cloud.xyz[a:b].astype(np.float64) + cloud.origin
            block["x"], block["y"], block["z"] = world[:, 0], world[:, 1], world[:, 2]
            if cloud.colors is not None:
                rgb = colors_to_uint8(cloud.colors[a:b])
                block["red"], block["green"], block["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
            for name, dt in extra_types.items():
                block[name] = np.asarray(cloud.extra[name][a:b]).astype(dt)
            f.write(block.tobytes())
