"""COPC sites: a survey cloud indexed once, each structure read by its bounds.

A COPC file (cloud-optimised point cloud, ``SITE.copc.laz``) is a LAS 1.4 LAZ file whose
compressed chunks are the nodes of an octree, with a hierarchy that says where each node
lies; a reader fetches only the nodes that meet a box (from a local file, or by HTTP range
requests from an object store).

:func:`index_copc` writes one from any LAS/LAZ file in bounded memory (copclib writes the
file; the octree is built here): the points are spilled to disk in square tiles, then each
tile is split in memory, node by node: a node keeps up to ``node_points`` points, drawn at
random, and hands the rest to its children, so every level is a uniform thinning of the
one below and no node on the way to a point is empty (readers walk down from the root).
:func:`read_copc` reads the points inside a box through laspy's ``CopcReader``.
"""

from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import BinaryIO

import laspy
import lazrs
import numpy as np

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError, PirqaInputError

from ._common import (
    check_coordinates,
    check_point_budget,
    fail,
    file_size,
    ints_to_local,
)
from .las import LAZ_BACKEND

NODE_POINTS = 50_000  # points a node keeps before its children take the rest
MAX_LEVEL = 16  # deeper than this, a node keeps all its points (duplicates stop splitting)
TILE_POINTS = 4_000_000  # about as many points as one tile holds in memory
_COPC_USER_ID = b"copc"
# laspy/lazrs errors on malformed files (the bytes come from users)
_PARSE_ERRORS = (laspy.errors.LaspyException, lazrs.LazrsError, ValueError, EOFError, OSError,
                 IndexError, KeyError, struct.error, RuntimeError)


def is_copc(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a COPC file (a LAS 1.4 file whose first VLR is the 'copc' info)."""
    try:
        with open(path, "rb") as f:
            head = f.read(COPC_HEAD_BYTES)
    except OSError:
        return False
    return is_copc_head(head)


COPC_HEAD_BYTES = 375 + 54  # the LAS 1.4 header and the first VLR's header


def is_copc_head(head: bytes) -> bool:
    """Whether a file's first ``COPC_HEAD_BYTES`` bytes are a COPC file's."""
    return len(head) >= COPC_HEAD_BYTES and head[:4] == b"LASF" and \
        head[375 + 2:375 + 18].rstrip(b"\0") == _COPC_USER_ID


def _target_format(fmt: laspy.PointFormat) -> int:
    """The COPC point format (6, 7 or 8) that keeps the source's colours and NIR."""
    names = set(fmt.dimension_names)
    if "nir" in names:
        return 8
    return 7 if "red" in names else 6


def _convert(chunk: laspy.ScaleAwarePointRecord, target: laspy.PointFormat,
             header: laspy.LasHeader) -> np.ndarray:
    """A chunk of source points as raw records of the COPC point format (same grid)."""
    out = laspy.ScaleAwarePointRecord.zeros(len(chunk), point_format=target,
                                            scales=header.scales, offsets=header.offsets)
    have = set(chunk.point_format.dimension_names)
    for name in target.dimension_names:
        if name in have:
            out[name] = chunk[name]
    if "scan_angle_rank" in have and "scan_angle" in target.dimension_names:
        out["scan_angle"] = np.round(np.asarray(chunk["scan_angle_rank"]) / 0.006)
    return out.array


class _Cube:
    """The octree's root cube and the cell of a point at a level."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, scale: np.ndarray, offset: np.ndarray):
        self.center = (lo + hi) / 2
        self.halfsize = float(max((hi - lo).max() / 2, 1e-3)) * (1 + 1e-9) + float(scale.max())
        self.scale, self.offset = scale, offset

    def cells(self, records: np.ndarray, level: int) -> np.ndarray:
        """(N, 3) int64 cell indices at ``level`` of raw records (their X, Y, Z)."""
        return self.cells_of([records[name] for name in "XYZ"], level)

    def cells_of(self, raw: Sequence[np.ndarray], level: int) -> np.ndarray:
        """(N, 3) int64 cell indices at ``level`` of raw X, Y and Z integers."""
        n = 1 << level
        size = 2 * self.halfsize / n
        corner = self.center - self.halfsize
        out = np.empty((len(raw[0]), 3), dtype=np.int64)
        for k in range(3):
            world = raw[k] * self.scale[k] + self.offset[k]
            out[:, k] = np.clip(np.floor((world - corner[k]) / size), 0, n - 1)
        return out


def _split(records: np.ndarray, cube: _Cube, level: int, node_points: int,
           rng: np.random.Generator, stop_level: int | None = None):
    """Yield ``(level, cx, cy, cz, records)`` of the nodes of ``records`` from ``level`` down.

    Each cell keeps up to ``node_points`` of its points (a random draw) and hands the rest to
    the next level. With ``stop_level``, the points left past it are yielded last as
    ``(None, ..., rest)``.
    """
    idx = rng.permutation(len(records))
    # the raw coordinates in the draw's order, carried from level to level with the points
    # still to place (cheaper than taking the 30-odd-byte records each level)
    raw = [records[name][idx] for name in "XYZ"]
    while len(idx):
        if stop_level is not None and level > stop_level:
            yield None, 0, 0, 0, records[idx]
            return
        cells = cube.cells_of(raw, level)
        key = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
        order = np.argsort(key, kind="stable")  # stable: the random priority within a cell
        key, idx, cells = key[order], idx[order], cells[order]
        raw = [r[order] for r in raw]
        first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        rank = np.arange(len(key)) - np.repeat(first, np.diff(np.r_[first, len(key)]))
        take = rank < node_points if level < MAX_LEVEL else np.ones(len(key), dtype=bool)
        kept, kept_cells = idx[take], cells[take]
        starts = np.flatnonzero(np.r_[True, (np.diff(key[take]) != 0)])
        ends = np.r_[starts[1:], len(kept)]
        for a, b in zip(starts, ends, strict=True):
            cx, cy, cz = (int(v) for v in kept_cells[a])
            yield level, cx, cy, cz, records[np.sort(kept[a:b])]
        idx = idx[~take]
        raw = [r[~take] for r in raw]
        level += 1


class _Tiler:
    """The nodes of one tile (a cell and all below it) from its points on disk, in bounded
    memory: a tile of up to ``2 * TILE_POINTS`` points is split in memory; a bigger one (a
    dense structure in a sparse survey) keeps its own node, a random draw of its points,
    and is spilled into its eight children, read and written a chunk at a time, and each
    child is a tile in turn."""

    def __init__(self, cube: _Cube, spill: Path, dtype: np.dtype, node_points: int,
                 rng: np.random.Generator, chunk_points: int):
        self.cube, self.spill, self.dtype = cube, spill, dtype
        self.node_points, self.rng, self.chunk = node_points, rng, max(chunk_points, 1)
        self.spilled = 0  # tiles spilled into their children (too big for memory)

    def _count(self, path: Path | None) -> int:
        return 0 if path is None else path.stat().st_size // self.dtype.itemsize

    def _chunks(self, path: Path, start: int = 0):
        n, size = self._count(path), self.dtype.itemsize
        for first in range(start, n, self.chunk):
            yield np.fromfile(path, dtype=self.dtype, count=min(self.chunk, n - first),
                              offset=first * size)

    def nodes(self, records: np.ndarray, path: Path | None, level: int, skip: int = 0):
        """Yield ``(level, cx, cy, cz, records)`` of the tile at ``level`` holding
        ``records`` and those in ``path`` past its first ``skip`` (deleted once read)."""
        total = len(records) + self._count(path) - skip
        if total <= 2 * TILE_POINTS or level >= MAX_LEVEL:
            parts = [records]
            if path is not None:
                parts.append(np.fromfile(path, dtype=self.dtype,
                                         offset=skip * self.dtype.itemsize))
                path.unlink()
            yield from _split(np.concatenate(parts), self.cube, level, self.node_points,
                              self.rng)
            return
        self.spilled += 1
        share = min(1.0, 2 * self.node_points / total)
        pool: list[np.ndarray] = []
        files: dict[tuple[int, int, int], BinaryIO] = {}
        names: dict[tuple[int, int, int], Path] = {}

        def spill(part: np.ndarray) -> None:
            drawn = self.rng.random(len(part)) < share
            drawn[:1] = not pool  # the tile's own node is never empty
            pool.append(part[drawn])
            rest = part[~drawn]
            cells = self.cube.cells(rest, level + 1)
            key = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
            order = np.argsort(key, kind="stable")
            key, rest, cells = key[order], rest[order], cells[order]
            first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]]) if len(key) \
                else np.empty(0, dtype=np.int64)
            for a, b in zip(first, np.r_[first[1:], len(key)], strict=True):
                child = (int(cells[a, 0]), int(cells[a, 1]), int(cells[a, 2]))
                if child not in files:
                    names[child] = self.spill / "{}-{}-{}-{}.bin".format(level + 1, *child)
                    files[child] = open(names[child], "wb")  # noqa: SIM115
                files[child].write(rest[a:b].tobytes())

        try:
            if len(records):
                spill(records)
            if path is not None:
                for part in self._chunks(path, start=skip):
                    spill(part)
                path.unlink()
        finally:
            for f in files.values():
                f.close()
        leftover = np.empty(0, dtype=self.dtype)
        for lv, cx, cy, cz, node in _split(np.concatenate(pool), self.cube, level,
                                           self.node_points, self.rng, stop_level=level):
            if lv is None:
                leftover = node
            else:
                yield lv, cx, cy, cz, node
        cells = self.cube.cells(leftover, level + 1)
        children = sorted(set(names) | {(int(a), int(b), int(c)) for a, b, c in cells})
        for child in children:
            mine = np.all(cells == child, axis=1)
            yield from self.nodes(leftover[mine], names.get(child), level + 1)


def index_copc(source: str | os.PathLike, target: str | os.PathLike, *,
               chunk_points: int = 2_000_000, node_points: int = NODE_POINTS,
               max_points: int | None = None, seed: int = 0,
               progress: Callable[[str, float], None] | None = None) -> dict:
    """Index the LAS/LAZ survey ``source`` into the COPC file ``target``.

    Memory stays bounded by one chunk of the source plus one tile of at most
    ``2 * TILE_POINTS`` points, whatever the survey's size and density (a denser tile is
    spilled again into its children, see :class:`_Tiler`); the points go through a spill
    folder beside ``target``. ``target`` appears only when complete (written under another
    name, then renamed). Returns counts: points, nodes, levels, tiles, spilled_tiles.
    """
    import copclib

    from .las import _check_layout, _read_crs, _wkt1

    source, target = Path(source), Path(target)
    size = file_size(source)
    read_evlrs = _check_layout(source, size, max_points)
    rng = np.random.default_rng(seed)
    report = lambda stage, f: progress(stage, f) if progress else None  # noqa: E731
    try:
        reader = laspy.open(source, laz_backend=LAZ_BACKEND, read_evlrs=read_evlrs)
    except _PARSE_ERRORS as exc:
        raise fail(source, f"not a readable LAS/LAZ file ({type(exc).__name__}: {exc})") from None
    spill = Path(tempfile.mkdtemp(prefix=".pirqa-index-", dir=target.parent))
    partial = target.with_name(target.name + ".partial")
    tiles: dict[int, BinaryIO] = {}
    try:
        with reader:
            header = reader.header
            n = int(header.point_count)
            check_point_budget(source, n, max_points)
            if n == 0:
                raise fail(source, "the file holds no points (its header declares 0)")
            scale = np.asarray(header.scales, dtype=np.float64)
            offset = np.asarray(header.offsets, dtype=np.float64)
            lo = np.asarray(header.mins, dtype=np.float64)
            hi = np.asarray(header.maxs, dtype=np.float64)
            check_coordinates(source, 0, n, lo, hi)
            cube = _Cube(lo, hi, scale, offset)
            target_format = laspy.PointFormat(_target_format(header.point_format))
            # tiles: level-`tile_level` cells, few enough to keep open, small enough to split
            tile_level = min(4, max(0, math.ceil(math.log(max(n / TILE_POINTS, 1), 4))))
            n_upper = sum(8 ** d for d in range(tile_level))
            # the pool: points drawn at random for the levels above the tiles, at most one
            # tile's worth (a sparse upper node keeps fewer points, the tiles the rest)
            pool_share = min(1.0, 2 * node_points * n_upper / n, TILE_POINTS / n) \
                if tile_level else 0.0
            counts: dict[int, int] = {}
            pool = []
            done = 0
            for chunk in reader.chunk_iterator(max(int(chunk_points), 1)):
                records = _convert(chunk, target_format, header)
                if pool_share:
                    drawn = rng.random(len(records)) < pool_share
                    pool.append(records[drawn])
                    records = records[~drawn]
                cells = cube.cells(records, tile_level)
                tile = (cells[:, 0] << 8 | cells[:, 1]) << 8 | cells[:, 2]
                order = np.argsort(tile, kind="stable")
                tile, records = tile[order], records[order]
                first = np.flatnonzero(np.r_[True, tile[1:] != tile[:-1]])
                for a, b in zip(first, np.r_[first[1:], len(tile)], strict=True):
                    t = int(tile[a])
                    if t not in tiles:
                        tiles[t] = open(spill / f"{t}.bin", "wb")  # noqa: SIM115
                    tiles[t].write(records[a:b].tobytes())
                    counts[t] = counts.get(t, 0) + int(b - a)
                done += len(chunk)
                report("spill", done / n)
            for f in tiles.values():
                f.close()
            if done < n:
                raise fail(source, f"truncated: header declares {n:,} points but the file "
                                   f"holds {done:,}")
            wkt = _read_crs(source, header)
        dtype = target_format.dtype()
        pool_records = np.concatenate(pool) if pool else np.empty(0, dtype=dtype)
        config = copclib.CopcConfigWriter(
            target_format.id, copclib.Vector3(*scale), copclib.Vector3(*offset),
            _wkt1(target, wkt) if wkt else "")
        writer = copclib.FileWriter(str(partial), config)
        info = writer.copc_config.copc_info
        info.center_x, info.center_y, info.center_z = (float(v) for v in cube.center)
        info.halfsize = cube.halfsize
        info.spacing = 2 * cube.halfsize / math.sqrt(node_points)
        writer.copc_config.las_header.min = copclib.Vector3(*lo)
        writer.copc_config.las_header.max = copclib.Vector3(*hi)
        nodes = levels = 0

        def add(level: int, cx: int, cy: int, cz: int, records: np.ndarray) -> None:
            nonlocal nodes, levels
            data = copclib.VectorChar(np.frombuffer(records.tobytes(), dtype=np.int8))
            writer.AddNode(copclib.VoxelKey(level, cx, cy, cz), data)
            nodes += 1
            levels = max(levels, level + 1)

        # the levels above the tiles, from the random pool; what it leaves goes to its tiles
        upper: dict[tuple, list[np.ndarray]] = {}
        leftover = np.empty(0, dtype=dtype)
        if tile_level:
            for level, cx, cy, cz, records in _split(pool_records, cube, 0, node_points, rng,
                                                     stop_level=tile_level - 1):
                if level is None:
                    leftover = records
                else:
                    upper[(level, cx, cy, cz)] = [records]
        left_tiles = cube.cells(leftover, tile_level)
        left_key = (left_tiles[:, 0] << 8 | left_tiles[:, 1]) << 8 | left_tiles[:, 2]
        all_tiles = sorted(set(counts) | {int(t) for t in np.unique(left_key)})
        tiler = _Tiler(cube, spill, dtype, node_points, rng, int(chunk_points))
        for i, t in enumerate(all_tiles):
            records = leftover[left_key == t]
            tx, ty, tz = t >> 16, (t >> 8) & 0xFF, t & 0xFF
            path = spill / f"{t}.bin" if t in counts else None
            skip = 0  # records of the tile's file taken by the nodes above it
            # a node above this tile with no point yet takes one of the tile's (readers walk
            # down from the root through every level)
            for d in range(tile_level):
                shift = tile_level - d
                key = (d, tx >> shift, ty >> shift, tz >> shift)
                if key not in upper:
                    if len(records):
                        upper[key] = [records[:1]]
                        records = records[1:]
                    elif path is not None and skip < counts[t]:
                        upper[key] = [np.fromfile(path, dtype=dtype, count=1,
                                                  offset=skip * dtype.itemsize)]
                        skip += 1
            for level, cx, cy, cz, node in tiler.nodes(records, path, tile_level, skip):
                add(level, cx, cy, cz, node)
            report("octree", (i + 1) / len(all_tiles))
        for (level, cx, cy, cz), parts in upper.items():
            add(level, cx, cy, cz, np.concatenate(parts))
        writer.Close()
        os.replace(partial, target)
    except (copclib_errors() + (MemoryError,)) as exc:
        raise fail(source, f"cannot index into COPC ({type(exc).__name__}: {exc})") from None
    finally:
        for f in tiles.values():
            f.close()
        shutil.rmtree(spill, ignore_errors=True)
        partial.unlink(missing_ok=True)
    return {"points": n, "nodes": nodes, "levels": levels, "tiles": len(all_tiles),
            "tile_level": tile_level, "spilled_tiles": tiler.spilled,
            "point_format": target_format.id,
            "bounds": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]}


def declared_points(path: str | os.PathLike) -> int | None:
    """The point count a LAS/LAZ file's header declares; None if it is not readable as one
    (:func:`index_copc` then says why)."""
    try:
        with laspy.open(str(path)) as reader:
            return int(reader.header.point_count)
    except _PARSE_ERRORS:
        return None


def copclib_errors() -> tuple[type[BaseException], ...]:
    """What copclib raises on a write it cannot make (it reports through RuntimeError)."""
    return (RuntimeError,)


def read_copc(source, bounds: tuple[float, float, float, float] | None = None, *,
              max_points: int | None = None, name: str | None = None) -> PointCloud:
    """Read the points of a COPC file inside ``bounds`` (x0, y0, x1, y1 in its CRS).

    ``source``: a path, or a seekable binary file object (such as
    :class:`pirqa.storage.RangedObject`, whose reads are range requests on the object
    store); ``name`` is what errors call it. Only the octree nodes that meet the box are
    fetched and decompressed; the points are then cut to the box exactly. Bounds that miss
    the survey raise a CloudReadError naming both boxes; so does a broken hierarchy.
    """
    reader, size, name = _open(source, name)
    with reader:
        header = reader.header
        _check_hierarchy(name, reader, header, size)
        query = None
        if bounds is not None:
            _check_box(name, header.mins, header.maxs, bounds)
            x0, y0, x1, y1 = (float(v) for v in bounds)
            query = laspy.copc.Bounds(mins=np.array([x0, y0]), maxs=np.array([x1, y1]))
        try:
            points = _query(reader, query)
        except _PARSE_ERRORS as exc:
            raise fail(name, f"the COPC hierarchy or a node is broken ({type(exc).__name__}: "
                             f"{exc}); index the survey again with `pirqa index`") from None
        crs = _copc_crs(name, reader.source, header)
    if bounds is not None:
        x, y = np.asarray(points.x), np.asarray(points.y)
        inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        points = points[inside]
    n = len(points)
    if n == 0:
        raise fail(name, "no points of the survey fall inside the requested bounds")
    check_point_budget(name, n, max_points, what="the requested bounds hold")
    return _to_cloud(name, points, header, crs)


def _query(reader: laspy.CopcReader, bounds: laspy.copc.Bounds | None
           ) -> laspy.ScaleAwarePointRecord:
    """The points of the octree nodes that meet ``bounds``, not cut to them: the caller cuts
    once, exactly (``CopcReader.query`` cuts them too, a mask and a copy of every record:
    a third of a structure's read)."""
    fetch = getattr(reader, "_fetch_and_decompress_points_of_nodes", None)
    if fetch is None or bounds is None:  # another laspy: its own query
        return reader.query(bounds=bounds)
    nodes = laspy.copc.load_octree_for_query(
        reader.source, reader.copc_info, reader.root_page,
        query_bounds=bounds.ensure_3d(reader.header.mins, reader.header.maxs))
    return fetch(nodes)


def _open(source, name: str | None) -> tuple[laspy.CopcReader, int, str]:
    """A CopcReader on a path or a seekable binary file, its size, and its name in errors."""
    if isinstance(source, str | os.PathLike):
        name = name or str(source)
        size = file_size(source)
        opened = str(source)
    else:
        name = name or "<object>"
        size = source.seek(0, os.SEEK_END)
        source.seek(0)
        opened = source
    try:
        reader = laspy.CopcReader.open(opened)
    except _PARSE_ERRORS as exc:
        raise fail(name, f"not a readable COPC file: its header or hierarchy is broken "
                         f"({type(exc).__name__}: {exc}); index the survey again with "
                         f"`pirqa index`") from None
    return reader, size, name


def check_copc(source, *, name: str | None = None) -> dict:
    """Check a COPC file's header and octree hierarchy (no point is decompressed); return its
    ``points`` and ``bounds`` (x0, y0, x1, y1). ``source`` as for :func:`read_copc`."""
    reader, size, name = _open(source, name)
    with reader:
        header = reader.header
        _check_hierarchy(name, reader, header, size)
        lo, hi = header.mins, header.maxs
        return {"points": int(header.point_count),
                "bounds": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])]}


def _check_hierarchy(path, reader: laspy.CopcReader, header: laspy.LasHeader,
                     size: int) -> None:
    """Refuse a hierarchy whose entries point outside the file or miss the header's points.

    laspy walks a garbled hierarchy without complaint and returns no points; the entries are
    small (32 bytes a node), so all of them are read and checked here first.
    """
    broken = "its COPC octree hierarchy is broken ({}); index the survey again with `pirqa index`"
    pages = [reader.root_page]
    total = 0
    seen_root = False
    while pages:
        if len(pages) > 100_000:
            raise fail(path, broken.format("too many hierarchy pages"))
        page = pages.pop()
        for key, entry in page.entries.items():
            level = key.level
            if not (0 <= level <= 32 and all(0 <= v < (1 << level) for v in
                                              (key.x, key.y, key.z))):
                raise fail(path, broken.format(f"a node key {key} lies outside the octree"))
            seen_root = seen_root or (level == 0 and entry.point_count != 0)
            if entry.point_count < -1 or (entry.point_count and not (
                    0 < entry.byte_size and 0 <= entry.offset and
                    entry.offset + entry.byte_size <= size)):
                raise fail(path, broken.format(f"node {key} points outside the file"))
            if entry.point_count == -1:
                reader.source.seek(entry.offset)
                pages.append(laspy.copc.HierarchyPage.from_bytes(
                    reader.source.read(entry.byte_size)))
            else:
                total += entry.point_count
    if not seen_root:
        raise fail(path, broken.format("it has no root node"))
    if total != header.point_count:
        raise fail(path, broken.format(f"its nodes hold {total:,} points, the header "
                                       f"declares {header.point_count:,}"))


def _copc_crs(path, source, header: laspy.LasHeader) -> str | None:
    """The CRS: copclib writes the WKT as an EVLR, which CopcReader's header does not load,
    so the EVLR headers are read from ``source`` (60 bytes each: a few range requests)."""
    from .las import _read_crs

    crs = _read_crs(path, header)
    if crs:
        return crs
    source.seek(235)
    first, count = struct.unpack("<QI", source.read(12))
    pos = first
    for _ in range(min(count, 64)):
        source.seek(pos)
        record = source.read(60)
        if len(record) < 60:
            return None
        user, record_id, length = record[2:18].rstrip(b"\0"), *struct.unpack_from("<HQ", record, 18)
        if user == b"LASF_Projection" and record_id == 2112 and length < 1 << 20:
            return source.read(length).decode("utf-8", "replace").strip("\x00 \n") or None
        pos += 60 + length
    return None


def copc_crs(path: str | os.PathLike) -> str | None:
    """The CRS of the COPC survey ``path`` (WKT), from its header and EVLRs only."""
    try:
        with laspy.CopcReader.open(str(path)) as reader:
            return _copc_crs(path, reader.source, reader.header)
    except _PARSE_ERRORS as exc:
        raise fail(path, f"not a readable COPC file ({type(exc).__name__}: {exc})") from None


def check_bounds(path: str | os.PathLike, bounds, *, structure: str | None = None) -> None:
    """Refuse ``bounds`` (x0, y0, x1, y1) that miss the COPC survey ``path`` (its header)."""
    try:
        with laspy.open(str(path)) as reader:
            lo, hi = reader.header.mins, reader.header.maxs
    except _PARSE_ERRORS as exc:
        raise fail(path, f"not a readable COPC file ({type(exc).__name__}: {exc})") from None
    _check_box(path, lo, hi, bounds, structure=structure)


def _check_box(path, lo, hi, bounds, *, structure: str | None = None) -> None:
    from pirqa.cloud import outside_survey

    why = outside_survey(bounds, (lo[0], lo[1], hi[0], hi[1]))
    if why:
        who = f"structure {structure!r}: " if structure else ""
        raise fail(path, f"{who}the requested bounds {why}")


def _to_cloud(path, points: laspy.ScaleAwarePointRecord, header: laspy.LasHeader,
              crs: str | None) -> PointCloud:
    scale = np.asarray(header.scales, dtype=np.float64)
    offset = np.asarray(header.offsets, dtype=np.float64)
    ints = np.empty((len(points), 3), dtype=np.int32)
    for k, c in enumerate("XYZ"):
        ints[:, k] = points.array[c]
    xyz, origin = ints_to_local(path, ints, scale, offset)
    dims = list(points.point_format.dimension_names)
    colors = None
    if all(c in dims for c in ("red", "green", "blue")):
        colors = np.stack([np.asarray(points[c], dtype=np.float32)
                           for c in ("red", "green", "blue")], axis=1)
        top = float(colors.max()) if len(colors) else 0.0
        colors /= np.float32(255.0 if top <= 255.0 else 65535.0)
    extra = {}
    for name in dims:
        if name in ("X", "Y", "Z", "red", "green", "blue"):
            continue
        extra[name] = np.array(points[name])
    from ._common import restore_flags

    return PointCloud(xyz=xyz, origin=origin, colors=colors, crs=crs, scale=scale,
                      las_offset=offset, extra=restore_flags(extra))


def check_index_target(source: Path, target: Path) -> None:
    """Refuse an ``pirqa index`` target that would overwrite its source or is not COPC-named."""
    if source.resolve() == target.resolve():
        raise PirqaInputError("the COPC file would overwrite its source; choose another --out",
                              source=str(target))
    if not target.name.lower().endswith(".copc.laz"):
        raise PirqaInputError("a COPC file's name ends in .copc.laz", source=str(target))
    if not target.parent.is_dir():
        raise PirqaInputError("the folder does not exist", source=str(target.parent))


__all__ = ["CloudReadError", "check_copc", "index_copc", "is_copc", "read_copc"]
