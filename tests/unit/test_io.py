"""Point-cloud I/O: round trips for every format, real LAS files, chunked reading."""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest

from pirqa.cloud import PointCloud
from pirqa.errors import PirqaInputError
from pirqa.io import SUPPORTED_EXTENSIONS, read_cloud, write_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"
IGN = REAL / "ign_lidarhd_houses_subset.laz"
AUTZEN = REAL / "autzen_trim.laz"
UTM = np.array([700_123.0, 8_500_456.0, 3_400.0])


def make_cloud(n: int = 2_000, *, seed: int = 0, colors: bool = True,
               extras: bool = True) -> PointCloud:
    """A cloud around a UTM-like position, on a 1 mm grid, with colours and extras."""
    rng = np.random.default_rng(seed)
    world = np.round(UTM + rng.uniform(0.0, [12.0, 7.0, 4.0], size=(n, 3)), 3)
    extra = {}
    if extras:
        extra = {"synthesised": rng.integers(0, 2, n).astype(np.uint8),
                 "shadow": rng.random(n) < 0.3,
                 "confidence": rng.random(n).astype(np.float32),
                 "truth_index": np.arange(n, dtype=np.int64)}
    return PointCloud.from_world(world, colors=rng.random((n, 3)) if colors else None,
                                 crs="EPSG:32718", extra=extra)


def assert_same_points(a: PointCloud, b: PointCloud, tol: float) -> None:
    assert len(a) == len(b)
    assert np.abs(a.world() - b.world()).max() <= tol


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("ext", [".ply", ".las", ".laz"])
def test_binary_round_trip_keeps_points_colours_extras_and_crs(tmp_path, ext):
    cloud = make_cloud()
    path = tmp_path / f"cloud{ext}"
    write_cloud(path, cloud)
    back = read_cloud(path)
    # the points sit on a 1 mm grid, which LAS (scale 0.001) and double PLY both hold exactly
    assert_same_points(cloud, back, tol=1e-6)
    assert back.xyz.dtype == np.float32 and back.origin.dtype == np.float64
    np.testing.assert_array_equal(back.origin, np.floor(cloud.world().min(axis=0)))
    step = 1 / 255 if ext == ".ply" else 1 / 65535
    assert np.abs(back.colors - cloud.colors).max() <= step / 2 + 1e-6
    assert pyproj.CRS(back.crs) == pyproj.CRS("EPSG:32718")
    np.testing.assert_array_equal(back.extra["synthesised"], cloud.extra["synthesised"])
    assert back.extra["shadow"].dtype == np.bool_
    np.testing.assert_array_equal(back.extra["shadow"], cloud.extra["shadow"])
    np.testing.assert_array_equal(back.extra["confidence"], cloud.extra["confidence"])
    np.testing.assert_array_equal(back.extra["truth_index"], cloud.extra["truth_index"])


@pytest.mark.parametrize("ext", [".xyz", ".txt", ".xyzrgb"])
def test_text_round_trip(tmp_path, ext):
    cloud = make_cloud(extras=False)
    path = tmp_path / f"cloud{ext}"
    write_cloud(path, cloud)
    back = read_cloud(path)
    assert_same_points(cloud, back, tol=1e-6)
    assert np.abs(back.colors - cloud.colors).max() <= 0.5 / 255 + 1e-6
    assert pyproj.CRS(back.crs) == pyproj.CRS("EPSG:32718")


@pytest.mark.parametrize("ext", [".ply", ".laz", ".xyz"])
def test_round_trip_without_colours(tmp_path, ext):
    cloud = make_cloud(n=300, colors=False, extras=False)
    cloud.crs = None
    path = tmp_path / f"plain{ext}"
    write_cloud(path, cloud)
    back = read_cloud(path)
    assert_same_points(cloud, back, tol=1e-6)
    assert back.colors is None
    assert back.crs is None


def test_extension_is_case_insensitive(tmp_path):
    cloud = make_cloud(n=50)
    write_cloud(tmp_path / "UPPER.PLY", cloud)
    assert len(read_cloud(tmp_path / "UPPER.PLY")) == 50
    assert set(SUPPORTED_EXTENSIONS) == {".ply", ".las", ".laz", ".xyz", ".txt", ".xyzrgb"}


def test_write_to_unknown_extension_is_refused(tmp_path):
    with pytest.raises(PirqaInputError, match=r"unknown extension '\.obj'.*\.ply"):
        write_cloud(tmp_path / "cloud.obj", make_cloud(n=10))


# ---------------------------------------------------------------- PLY variants


def _ply_bytes(fmt: str, props: list[tuple[str, str]], rows: np.ndarray, *,
               before: str = "", after: str = "", comments: tuple[str, ...] = ()) -> bytes:
    head = ["ply", f"format {fmt} 1.0", *(f"comment {c}" for c in comments)]
    if before:
        head.append(before)
    head.append(f"element vertex {len(rows)}")
    head += [f"property {t} {name}" for name, t in props]
    if after:
        head.append(after)
    head.append("end_header")
    return ("\n".join(head) + "\n").encode("ascii")


def test_ascii_ply_with_comments_uchar_colours_and_extra(tmp_path):
    props = [("x", "float"), ("y", "float"), ("z", "float"), ("red", "uchar"),
             ("green", "uchar"), ("blue", "uchar"), ("quality", "float")]
    rows = np.array([[1.5, 2.0, 3.25, 255, 0, 51, 0.5], [-1.0, 0.0, 10.0, 0, 255, 102, 1.0]])
    body = "\n".join(" ".join(f"{v:g}" for v in row) for row in rows) + "\n"
    path = tmp_path / "ascii.ply"
    path.write_bytes(_ply_bytes("ascii", props, rows, comments=("made by hand", "crs EPSG:4978"))
                     + body.encode())
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.world(), rows[:, :3])
    np.testing.assert_allclose(cloud.colors, rows[:, 3:6] / 255, atol=1e-7)
    np.testing.assert_allclose(cloud.extra["quality"], [0.5, 1.0])
    assert cloud.crs == "EPSG:4978"
    np.testing.assert_array_equal(cloud.origin, [-1.0, 0.0, 3.0])


def test_big_endian_double_ply_with_ushort_colours_and_other_elements(tmp_path):
    n = 100
    rng = np.random.default_rng(3)
    dtype = np.dtype([("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", ">u2"),
                      ("green", ">u2"), ("blue", ">u2"), ("intensity", ">i2")])
    table = np.zeros(n, dtype)
    for name in "xyz":
        table[name] = UTM["xyz".index(name)] + rng.uniform(0, 5, n)
    for name in ("red", "green", "blue"):
        table[name] = rng.integers(0, 65536, n)
    table["intensity"] = rng.integers(-300, 300, n)
    props = [("x", "double"), ("y", "double"), ("z", "double"), ("red", "ushort"),
             ("green", "ushort"), ("blue", "ushort"), ("intensity", "short")]
    # a fixed-size element before the vertices and a face list after them are skipped
    camera = np.zeros(1, np.dtype([("k", ">f4")] * 1)).tobytes()
    head = _ply_bytes("binary_big_endian", props, table,
                      before="element camera 1\nproperty float k",
                      after="element face 1\nproperty list uchar int vertex_indices")
    face = bytes([3]) + np.array([0, 1, 2], ">i4").tobytes()
    path = tmp_path / "big.ply"
    path.write_bytes(head + camera + table.tobytes() + face)
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.world(), np.column_stack([table[c] for c in "xyz"]),
                               atol=1e-6)
    np.testing.assert_allclose(cloud.colors[:, 0], table["red"] / 65535, atol=1e-6)
    np.testing.assert_array_equal(cloud.extra["intensity"], table["intensity"])
    assert cloud.extra["intensity"].dtype == np.int16


def test_ply_float_colours_in_unit_range(tmp_path):
    props = [("x", "float"), ("y", "float"), ("z", "float"), ("red", "float"),
             ("green", "float"), ("blue", "float")]
    table = np.zeros(3, np.dtype([(name, "<f4") for name, _ in props]))
    table["red"] = [0.0, 0.5, 1.0]
    path = tmp_path / "floatrgb.ply"
    path.write_bytes(_ply_bytes("binary_little_endian", props, table) + table.tobytes())
    np.testing.assert_allclose(read_cloud(path).colors[:, 0], [0.0, 0.5, 1.0])


# ---------------------------------------------------------------- XYZ variants


def test_xyz_comma_separated_with_255_colours(tmp_path):
    path = tmp_path / "points.txt"
    path.write_text("# x,y,z,r,g,b\n1.0, 2.0, 3.0, 255, 128, 0\n4,5,6,0,0,255\n")
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.world(), [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(cloud.colors, [[1, 128 / 255, 0], [0, 0, 1]], atol=1e-7)


def test_xyz_unit_range_colours_and_three_columns(tmp_path):
    rgb = tmp_path / "unit.xyzrgb"
    rgb.write_text("0 0 0 0.5 0.25 1\n1 1 1 0 0 0\n")
    np.testing.assert_allclose(read_cloud(rgb).colors[0], [0.5, 0.25, 1.0])
    plain = tmp_path / "plain.xyz"
    plain.write_text("700000.25 8500000.5 3000.125\n700001 8500001 3001\n")
    cloud = read_cloud(plain)
    assert cloud.colors is None
    np.testing.assert_array_equal(cloud.origin, [700000, 8500000, 3000])
    np.testing.assert_allclose(cloud.world()[0], [700000.25, 8500000.5, 3000.125])


# ---------------------------------------------------------------- real LAS files


@pytest.mark.parametrize(("path", "n", "epsg"), [(IGN, 70_840, 2154), (AUTZEN, 110_000, None)])
def test_real_laz_reads_with_crs_scale_offset(path, n, epsg):
    with laspy.open(path) as reader:
        header = reader.header
        las = reader.read()
    cloud = read_cloud(path)
    assert len(cloud) == n
    np.testing.assert_array_equal(cloud.scale, header.scales)
    np.testing.assert_array_equal(cloud.las_offset, header.offsets)
    crs = pyproj.CRS(cloud.crs)
    assert crs == header.parse_crs()
    if epsg is not None:
        assert crs.to_epsg() == epsg
    else:  # Autzen: a custom Lambert conformal conic in feet
        assert crs.axis_info[0].unit_name in ("foot", "International foot")
    truth = np.column_stack([las.x, las.y, las.z])
    np.testing.assert_array_equal(cloud.origin, np.floor(truth.min(axis=0)))
    # float32 around the local origin keeps far better than a millimetre
    assert np.abs(cloud.world() - truth).max() < 1e-4
    assert cloud.colors.min() >= 0 and cloud.colors.max() <= 1 and cloud.colors.max() > 0.5
    np.testing.assert_array_equal(cloud.extra["classification"], np.asarray(las.classification))
    np.testing.assert_array_equal(cloud.extra["intensity"], np.asarray(las.intensity))


def test_ign_buildings_and_extra_bytes_are_kept():
    cloud = read_cloud(IGN)
    assert np.count_nonzero(cloud.extra["classification"] == 6) > 1_000
    assert "nir" in cloud.extra and "entropy" in cloud.extra
    assert cloud.extra["ClusterID"].dtype == np.int64


@pytest.mark.parametrize("source", [IGN, AUTZEN])
@pytest.mark.parametrize("ext", [".laz", ".las"])
def test_real_laz_written_back_overlays_the_original(tmp_path, source, ext):
    cloud = read_cloud(source)
    out = tmp_path / f"back{ext}"
    write_cloud(out, cloud)
    original = laspy.read(source)
    written = laspy.read(out)
    np.testing.assert_array_equal(written.header.scales, original.header.scales)
    np.testing.assert_array_equal(written.header.offsets, original.header.offsets)
    assert written.header.parse_crs() == original.header.parse_crs()
    # same integer grid: the overlay is exact, far below a millimetre
    for dim in ("X", "Y", "Z"):
        np.testing.assert_array_equal(np.asarray(written[dim]), np.asarray(original[dim]))
    world_out = np.column_stack([written.x, written.y, written.z])
    world_in = np.column_stack([original.x, original.y, original.z])
    assert np.abs(world_out - world_in).max() < 1e-3
    for dim in ("classification", "intensity", "gps_time", "return_number", "point_source_id"):
        np.testing.assert_array_equal(np.asarray(written[dim]), np.asarray(original[dim]))
    # colours are written as 16-bit (Autzen's source holds 8-bit values in 16-bit fields)
    assert np.abs(read_cloud(out).colors - cloud.colors).max() <= 0.5 / 65535 + 1e-7


def test_synthesised_flag_becomes_a_las_extra_byte_dimension(tmp_path):
    cloud = read_cloud(IGN)
    cloud.extra["synthesised"] = (np.arange(len(cloud)) % 3 == 0).astype(np.uint8)
    write_cloud(tmp_path / "flagged.laz", cloud)
    las = laspy.read(tmp_path / "flagged.laz")
    assert "synthesised" in las.point_format.extra_dimension_names
    np.testing.assert_array_equal(np.asarray(las["synthesised"]), cloud.extra["synthesised"])


# ---------------------------------------------------------------- chunked reading


@pytest.mark.parametrize("source", [IGN, AUTZEN])
def test_chunked_las_reading_gives_the_same_cloud(source):
    whole = read_cloud(source, chunk_points=10**7)
    chunked = read_cloud(source, chunk_points=7_777)
    np.testing.assert_array_equal(chunked.xyz, whole.xyz)
    np.testing.assert_array_equal(chunked.origin, whole.origin)
    np.testing.assert_array_equal(chunked.colors, whole.colors)
    assert chunked.extra.keys() == whole.extra.keys()
    for name in whole.extra:
        np.testing.assert_array_equal(chunked.extra[name], whole.extra[name])


def test_chunked_ply_reading_gives_the_same_cloud(tmp_path):
    cloud = make_cloud(n=5_001)
    write_cloud(tmp_path / "c.ply", cloud)
    whole = read_cloud(tmp_path / "c.ply", chunk_points=10**7)
    chunked = read_cloud(tmp_path / "c.ply", chunk_points=333)
    np.testing.assert_array_equal(chunked.xyz, whole.xyz)
    np.testing.assert_array_equal(chunked.colors, whole.colors)
    np.testing.assert_array_equal(chunked.extra["shadow"], whole.extra["shadow"])


def test_las_reading_peak_memory_stays_near_the_output(tmp_path):
    import tracemalloc

    n = 400_000
    rng = np.random.default_rng(1)
    world = np.round(UTM + rng.uniform(0, 50, (n, 3)), 3)
    write_cloud(tmp_path / "big.laz", PointCloud.from_world(world, colors=rng.random((n, 3))))
    tracemalloc.start()
    try:
        cloud = read_cloud(tmp_path / "big.laz", chunk_points=50_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    output = cloud.xyz.nbytes + cloud.colors.nbytes + sum(v.nbytes for v in cloud.extra.values())
    assert peak < 1.5 * output
