"""Point-cloud files: PLY, LAS/LAZ and XYZ text, read into and written from a PointCloud.

>>> cloud = read_cloud("site.laz")          # doctest: +SKIP
>>> write_cloud("structure.ply", cloud)     # doctest: +SKIP

The format follows the file's extension. Anything unreadable (missing, empty, truncated,
garbage, non-finite or absurd coordinates, a header that claims more points than the file
or the machine can hold) raises :class:`pirqa.errors.CloudReadError` naming the file and
the reason; a header's point count is checked before any array is allocated, and against
the caller's points budget (``max_points``) before any point is decoded.
"""

from __future__ import annotations

import os
from pathlib import Path

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError, PirqaInputError

from .ply import read_ply, write_ply
from .xyz import read_xyz, write_xyz

__all__ = ["SUPPORTED_EXTENSIONS", "read_cloud", "read_crs", "write_cloud"]


# laspy and pyproj take a second to import: only LAS/LAZ files load them
def read_las(path, **kwargs) -> PointCloud:
    from .las import read_las as read

    return read(path, **kwargs)


def write_las(path, cloud: PointCloud, **kwargs) -> None:
    from .las import write_las as write

    write(path, cloud, **kwargs)


_READERS = {".ply": read_ply, ".las": read_las, ".laz": read_las,
            ".xyz": read_xyz, ".txt": read_xyz, ".xyzrgb": read_xyz}
_WRITERS = {".ply": write_ply, ".las": write_las, ".laz": write_las,
            ".xyz": write_xyz, ".txt": write_xyz, ".xyzrgb": write_xyz}
SUPPORTED_EXTENSIONS = tuple(sorted(_READERS))
DEFAULT_CHUNK_POINTS = 1_000_000


def _extension(path: str | os.PathLike) -> str:
    return Path(path).suffix.lower()


def _unsupported(path, ext: str) -> str:
    what = f"unknown extension {ext!r}" if ext else "no file extension"
    return f"{what}; supported: {', '.join(SUPPORTED_EXTENSIONS)}"


def read_cloud(path: str | os.PathLike, *, chunk_points: int = DEFAULT_CHUNK_POINTS,
               max_points: int | None = None,
               bounds: tuple[float, float, float, float] | None = None) -> PointCloud:
    """Read a point cloud, choosing the format by the file's extension.

    With ``bounds`` (x0, y0, x1, y1 in the file's CRS), a COPC file (``pirqa index``) gives
    only the points inside them, fetching only the octree nodes that meet the box; other
    formats are read whole (the footprint crop cuts them).

    Parameters
    ----------
    path
        A ``.ply``, ``.las``, ``.laz``, ``.xyz``, ``.txt`` or ``.xyzrgb`` file.
    chunk_points
        How many points the binary readers convert at a time; bounds the memory used on
        top of the output arrays.

    Returns
    -------
    PointCloud
        ``xyz`` (N, 3) float32 around ``origin`` (float64, the minimum corner rounded down
        to a metre), colours 0..1 if the file has them, and the source's CRS, LAS scale and
        offset and other per-point attributes where the format carries them.

    Raises
    ------
    CloudReadError
        For any file that cannot give a usable cloud; the message names the file and why.
    """
    ext = _extension(path)
    reader = _READERS.get(ext)
    if reader is None:
        raise CloudReadError(_unsupported(path, ext), source=str(path))
    if bounds is not None and ext == ".laz":
        from .copc import is_copc, read_copc

        if is_copc(path):
            return read_copc(path, bounds, max_points=max_points)
    return reader(path, chunk_points=chunk_points, max_points=max_points)


def read_crs(path: str | os.PathLike) -> str | None:
    """The CRS a cloud file declares (what :func:`read_cloud` puts in ``crs``), read from its
    header only: LAS/LAZ (and COPC) VLRs, a PLY's ``comment crs`` line; None for XYZ text or
    a file that declares none."""
    ext = _extension(path)
    if ext not in _READERS:
        raise CloudReadError(_unsupported(path, ext), source=str(path))
    if ext == ".laz":
        from .copc import copc_crs, is_copc

        if is_copc(path):
            return copc_crs(path)
    if ext in (".las", ".laz"):
        from .las import read_las_crs

        return read_las_crs(path)
    if ext == ".ply":
        from .ply import _open_header

        return _open_header(path, None)[0].crs
    return None


def write_cloud(path: str | os.PathLike, cloud: PointCloud) -> None:
    """Write ``cloud`` in the format given by the extension of ``path``.

    PLY: binary little-endian, double world coordinates, uchar colours, extras as
    properties. LAS/LAZ: the cloud's scale/offset/CRS when present (so a cloud read from
    LAS overlays its source exactly), extras as standard or extra-byte dimensions. XYZ
    text: world coordinates and 0..255 colours; extras are not written.
    """
    ext = _extension(path)
    writer = _WRITERS.get(ext)
    if writer is None:
        raise PirqaInputError(_unsupported(path, ext), source=str(path))
    writer(path, cloud)
