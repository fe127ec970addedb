"""The structures of a footprint file and their clouds, for ``pirqa project`` / ``complete``.

A COPC survey (``pirqa index``) gives each structure only the points inside its footprint's
bounds; any other cloud is read once and shared by every structure. The footprints are in the
cloud's CRS already (``load_footprints(path, read_crs(cloud))``).
"""

from __future__ import annotations

from collections.abc import Iterator


def structure_clouds(cloud_path, structures, *, buffer_m: float) -> Iterator[tuple]:
    """Yield ``(name, footprint, cloud)`` for each structure, its cloud not yet cropped.

    Every structure's bounds are checked against a COPC survey's before any is read, so a
    footprint outside the survey fails the command before it writes anything.
    """
    from pirqa.io import read_cloud
    from pirqa.io.copc import check_bounds, copc_crs, is_copc
    from pirqa.mcop.footprint import footprint_bounds
    from pirqa.mcop.units import crs_units
    from pirqa.progress import step

    if str(cloud_path).lower().endswith(".laz") and is_copc(cloud_path):
        buffer = float(buffer_m) / crs_units(copc_crs(cloud_path),
                                             source=str(cloud_path)).horizontal
        boxes = [footprint_bounds(fp, buffer) for _, fp in structures]
        for (name, _), box in zip(structures, boxes, strict=True):
            check_bounds(cloud_path, box, structure=name)
        for (name, fp), box in zip(structures, boxes, strict=True):
            with step(f"reading {name}'s bounds from {cloud_path}"):
                cloud = read_cloud(cloud_path, bounds=box)
            yield name, fp, cloud
        return
    with step(f"reading {cloud_path}"):
        cloud = read_cloud(cloud_path)
    for name, fp in structures:
        yield name, fp, cloud
