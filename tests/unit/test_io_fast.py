"""The fast data path against its references: the compiled PLY reader against the NumPy
one, the compiled footprint crop against the NumPy crop, MCOP files written stored (not
deflated) with old compressed files still read."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError
from pirqa.io import read_cloud, write_cloud
from pirqa.io.ply import read_ply, read_ply_reference
from pirqa.mcop import crop_to_footprint, load_mcop, parse_footprint, project_cloud, save_mcop
from pirqa.mcop.footprint import crop_mask, crop_mask_reference

REAL = Path("/work/shared/data/real")
REAL_SCANS = sorted(REAL.glob("*.laz")) if REAL.is_dir() else []


def assert_same_cloud(a: PointCloud, b: PointCloud) -> None:
    np.testing.assert_array_equal(a.origin, b.origin)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert a.xyz.dtype == b.xyz.dtype == np.float32
    if b.colors is None:
        assert a.colors is None
    else:
        np.testing.assert_array_equal(a.colors, b.colors)
    assert a.crs == b.crs
    assert list(a.extra) == list(b.extra)
    for name, values in b.extra.items():
        assert a.extra[name].dtype == values.dtype, name
        np.testing.assert_array_equal(a.extra[name], values)


def write_raw_ply(path: Path, table: np.ndarray, *, fmt: str = "binary_little_endian",
                  before: str = "", after: bytes = b"", comments=("crs EPSG:32718",)) -> Path:
    """A PLY file holding ``table`` (a structured array) as its vertex element."""
    types = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int",
             "u4": "uint", "f4": "float", "f8": "double"}
    lines = ["ply", f"format {fmt} 1.0", *(f"comment {c}" for c in comments)]
    if before:
        lines.append(before)
    lines.append(f"element vertex {len(table)}")
    for name in table.dtype.names:
        dt = table.dtype.fields[name][0]
        lines.append(f"property {types[dt.kind + str(dt.itemsize)]} {name}")
    if after:
        lines += ["element face 1", "property list uchar int vertex_indices"]
    lines.append("end_header")
    head = ("\n".join(lines) + "\n").encode("ascii")
    if fmt == "ascii":
        body = "\n".join(" ".join(repr(v.item()) for v in row) for row in table).encode() + b"\n"
    else:
        body = table.tobytes()
    path.write_bytes(head + body + after)
    return path


def survey_table(n: int, *, coord: str = "<f8", color: str | None = "u1", seed: int = 0,
                 extras=(("classification", "u1"), ("intensity", "<u2"), ("gps_time", "<f8"))):
    """Points of a 40 m wall at UTM coordinates (x ~ 712 km, y ~ 8 502 km, z ~ 4 km)."""
    rng = np.random.default_rng(seed)
    fields = [("x", coord), ("y", coord), ("z", coord)]
    if color:
        fields += [("red", color), ("green", color), ("blue", color)]
    fields += list(extras)
    table = np.zeros(n, dtype=fields)
    table["x"] = 712_478.123456789 + rng.uniform(0, 40, n)
    table["y"] = 8_502_233.987654321 + rng.uniform(0, 1.2, n)
    table["z"] = 4_022.5 + rng.uniform(0, 3, n)
    if color:
        top = 1.0 if color.lstrip("<>").startswith("f") else np.iinfo(np.dtype(color)).max
        for c in ("red", "green", "blue"):
            table[c] = rng.uniform(0, top, n)
    for name, _ in extras:
        table[name] = rng.integers(0, 200, n)
    return table


@pytest.mark.skipif(not REAL_SCANS, reason="the real scans are not on this machine")
@pytest.mark.parametrize("scan", REAL_SCANS, ids=lambda p: p.name)
def test_fast_reader_matches_the_reference_on_the_real_scans(scan, tmp_path):
    source = read_cloud(scan)
    path = tmp_path / "scan.ply"
    write_cloud(path, source)  # double world coordinates, uchar colours, every dimension
    fast = read_ply(path)
    assert_same_cloud(fast, read_ply_reference(path))
    # and the survey coordinates survive: the world positions match the LAS file's
    np.testing.assert_allclose(fast.world(), source.world(), rtol=0, atol=1e-3)


@pytest.mark.parametrize("coord", ["<f8", "<f4", "<i4"])
@pytest.mark.parametrize("color", ["u1", "<u2", "<f4", None])
def test_fast_reader_matches_the_reference_on_synthetic_files(coord, color, tmp_path):
    table = survey_table(5_000, coord=coord, color=color)
    if coord == "<i4":
        table["x"] -= 712_000  # integer coordinates: a grid in metres
        table["y"] -= 8_502_000
    path = write_raw_ply(tmp_path / "points.ply", table)
    fast = read_ply(path)
    assert_same_cloud(fast, read_ply_reference(path))
    assert len(fast) == 5_000 and fast.crs == "EPSG:32718"


def test_double_survey_coordinates_are_offset_in_float64(tmp_path):
    table = survey_table(20_000)
    cloud = read_ply(write_raw_ply(tmp_path / "survey.ply", table))
    world = np.stack([table[c] for c in "xyz"], axis=1)
    np.testing.assert_array_equal(cloud.origin, np.floor(world.min(axis=0)))
    # the subtraction is exact in float64 before the one rounding to float32
    np.testing.assert_array_equal(cloud.xyz, (world - cloud.origin).astype(np.float32))
    assert np.abs(cloud.world() - world).max() < 1e-5  # ~10 um at 8 500 km


@pytest.mark.parametrize("layout", ["big_endian", "ascii", "element_before", "face_after"])
def test_other_layouts_read_the_same_as_the_reference(layout, tmp_path):
    table = survey_table(300, extras=(("classification", "u1"),))
    kwargs = {}
    if layout == "big_endian":
        table = table.astype(table.dtype.newbyteorder(">"))
        kwargs["fmt"] = "binary_big_endian"
    elif layout == "ascii":
        kwargs["fmt"] = "ascii"
    path = tmp_path / f"{layout}.ply"
    if layout == "element_before":
        camera = np.zeros(2, dtype=[("cx", "<f4"), ("cy", "<f4")])
        head_table = camera.tobytes() + table.tobytes()
        write_raw_ply(path, table, before="element camera 2\nproperty float cx\n"
                                          "property float cy")
        raw = path.read_bytes()
        cut = raw.index(b"end_header\n") + len(b"end_header\n")
        path.write_bytes(raw[:cut] + head_table)
    elif layout == "face_after":
        write_raw_ply(path, table, after=b"\x03" + np.arange(3, dtype="<i4").tobytes())
    else:
        write_raw_ply(path, table, **kwargs)
    fast = read_ply(path)
    assert_same_cloud(fast, read_ply_reference(path))
    reference_xyz = np.stack([table[c].astype(np.float64) for c in "xyz"], axis=1)
    np.testing.assert_allclose(fast.world(), reference_xyz, rtol=0, atol=1e-3)


def test_non_finite_and_truncated_files_fail_as_the_reference_does(tmp_path):
    table = survey_table(1_000)
    table["z"][[3, 500]] = np.nan
    table["x"][7] = np.inf
    path = write_raw_ply(tmp_path / "nan.ply", table)
    messages = []
    for reader in (read_ply, read_ply_reference):
        with pytest.raises(CloudReadError, match="3 of 1,000 points have NaN") as exc:
            reader(path)
        messages.append(str(exc.value))
    assert messages[0] == messages[1]
    raw = write_raw_ply(tmp_path / "short.ply", survey_table(1_000)).read_bytes()
    (tmp_path / "short.ply").write_bytes(raw[:-10])
    with pytest.raises(CloudReadError, match="truncated"):
        read_ply(tmp_path / "short.ply")


# ----------------------------------------------------------------------------- crop


def _footprint(kind: str, rng: np.random.Generator):
    if kind == "ring":
        angles = np.sort(rng.uniform(0, 2 * np.pi, 7))
        radius = rng.uniform(3, 8, 7)
        ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
        coords = [[(712_480.0 + x, 8_502_240.0 + y) for x, y in [*ring, ring[0]]]]
        geometry = {"type": "Polygon", "coordinates": coords}
    else:
        line = np.cumsum(rng.uniform([1, -3], [4, 3], (5, 2)), axis=0)  # x grows: no crossing
        geometry = {"type": "LineString",
                    "coordinates": [(712_480.0 + x, 8_502_240.0 + y) for x, y in line]}
    return parse_footprint({"type": "Feature", "geometry": geometry, "properties": {}})


@pytest.mark.parametrize("kind", ["ring", "line"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_crop_matches_the_reference(kind, seed):
    rng = np.random.default_rng(seed)
    fp = _footprint(kind, rng)
    origin = np.array([712_470.0, 8_502_230.0, 4_000.0])
    xyz = rng.uniform([-5, -5, 0], [25, 25, 5], (200_000, 3)).astype(np.float32)
    # points on the raster's cell edges, where floor() decides
    xyz[:1000, :2] = np.round(xyz[:1000, :2] / 0.05) * 0.05
    for buffer_m in (0.0, 0.5, 1.5) if kind == "ring" else (0.3, 1.5):  # a line has no inside
        fast = crop_mask(xyz, fp, buffer_m=buffer_m, origin_xy=origin[:2])
        reference = crop_mask_reference(xyz[:, :2], fp, buffer_m=buffer_m,
                                        origin_xy=origin[:2])
        np.testing.assert_array_equal(fast, reference)
        assert 0 < fast.sum() < len(xyz)


def test_crop_keeps_a_structure_s_own_cloud_without_copying():
    rng = np.random.default_rng(4)
    fp = _footprint("ring", rng)
    cloud = PointCloud(xyz=rng.uniform([8, 8, 0], [12, 12, 3], (1_000, 3)),
                       origin=[712_470.0, 8_502_230.0, 0.0], extra={"k": np.arange(1_000)})
    kept = crop_to_footprint(cloud, fp, buffer_m=1.5)
    assert len(kept) == len(cloud) and np.shares_memory(kept.xyz, cloud.xyz)
    kept.extra["synthesised"] = np.zeros(1_000, dtype=np.uint8)
    assert "synthesised" not in cloud.extra  # a new cloud, sharing only the arrays
    wider = PointCloud(xyz=np.concatenate([cloud.xyz, [[100, 100, 0]]]), origin=cloud.origin)
    assert len(crop_to_footprint(wider, fp, buffer_m=1.5)) == 1_000


# ----------------------------------------------------------------------------- MCOP files


def _image():
    rng = np.random.default_rng(0)
    fp = parse_footprint({"type": "Feature", "properties": {"expected_height_m": 2.0},
                          "geometry": {"type": "LineString",
                                       "coordinates": [(0.0, 0.0), (4.0, 0.0)]}})
    x = rng.uniform(0, 4, 40_000)
    z = rng.uniform(0, 2, 40_000)
    y = rng.choice([-0.2, 0.2], 40_000)
    return project_cloud(PointCloud(xyz=np.stack([x, y, z], axis=1)), fp, pixel_size=0.05,
                         height_px=128)


def test_mcop_files_are_stored_and_old_compressed_files_still_load(tmp_path):
    image = _image()
    save_mcop(tmp_path / "new.npz", image)
    with zipfile.ZipFile(tmp_path / "new.npz") as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
    # an older file: the same members deflated, as np.savez_compressed wrote them
    old = io.BytesIO()
    with zipfile.ZipFile(tmp_path / "new.npz") as src, \
            zipfile.ZipFile(old, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    (tmp_path / "old.npz").write_bytes(old.getvalue())
    assert (tmp_path / "old.npz").stat().st_size < (tmp_path / "new.npz").stat().st_size
    for name in ("new.npz", "old.npz"):
        back = load_mcop(tmp_path / name)
        np.testing.assert_array_equal(back.channels, image.channels)
        np.testing.assert_array_equal(back.mask, image.mask)
        assert back.paths == image.paths


# ----------------------------------------------------------------------------- LAZ


def test_parallel_laz_decompression_reads_what_the_serial_decoder_reads(tmp_path, monkeypatch):
    import laspy

    from pirqa.io import las

    assert las.LAZ_BACKEND == laspy.LazBackend.LazrsParallel  # lazrs ships the parallel one
    table = survey_table(180_000, color="<u2", extras=(("classification", "u1"),))
    cloud = read_ply(write_raw_ply(tmp_path / "site.ply", table))
    write_cloud(tmp_path / "site.laz", cloud)  # lazrs writes 50 000-point chunks: four here
    sources = [tmp_path / "site.laz", *REAL_SCANS]
    parallel = [read_cloud(p) for p in sources]
    monkeypatch.setattr(las, "LAZ_BACKEND", laspy.LazBackend.Lazrs)
    for path, fast in zip(sources, parallel, strict=True):
        assert_same_cloud(fast, read_cloud(path))
