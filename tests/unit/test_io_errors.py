"""Bad cloud files: each one raises CloudReadError naming the file and the reason."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError, PirqaInputError
from pirqa.io import read_cloud, write_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"
ALL_EXTENSIONS = [".ply", ".las", ".laz", ".xyz", ".txt", ".xyzrgb"]


def small_cloud(n: int = 1_000) -> PointCloud:
    rng = np.random.default_rng(5)
    world = np.round([700_000.0, 8_500_000.0, 3_000.0] + rng.uniform(0, 5, (n, 3)), 3)
    return PointCloud.from_world(world, colors=rng.random((n, 3)))


def read_error(path) -> str:
    with pytest.raises(CloudReadError) as info:
        read_cloud(path)
    message = str(info.value)
    assert str(path) in message  # every message names the file
    assert info.value.source == str(path)
    return message


@pytest.mark.parametrize("ext", ALL_EXTENSIONS)
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"empty{ext}"
    path.write_bytes(b"")
    assert "empty file" in read_error(path)


@pytest.mark.parametrize("ext", ALL_EXTENSIONS)
def test_garbage_bytes(tmp_path, ext):
    path = tmp_path / f"garbage{ext}"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    message = read_error(path)
    assert any(word in message for word in ("not a", "not text", "malformed", "corrupt"))


def test_missing_file_and_directory(tmp_path):
    assert "file not found" in read_error(tmp_path / "nowhere.ply")
    folder = tmp_path / "folder.laz"
    folder.mkdir()
    assert "not a regular file" in read_error(folder)


@pytest.mark.parametrize("name", ["scan.e57", "scan.PCD", "scan"])
def test_unknown_extension_names_it_and_the_supported_ones(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"whatever")
    message = read_error(path)
    suffix = Path(name).suffix.lower()
    assert (f"unknown extension '{suffix}'" if suffix else "no file extension") in message
    for ext in ALL_EXTENSIONS:
        assert ext in message


def test_truncated_binary_ply(tmp_path):
    path = tmp_path / "cut.ply"
    write_cloud(path, small_cloud(1_000))
    data = path.read_bytes()
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    point_size = (len(data) - header_end) // 1_000  # 3 doubles + 3 uchar = 27 bytes
    path.write_bytes(data[:header_end + 412 * point_size + 5])
    assert "truncated: header declares 1,000 vertices but the file holds 412" in read_error(path)


def test_truncated_ascii_ply(tmp_path):
    path = tmp_path / "cut_ascii.ply"
    lines = ["ply", "format ascii 1.0", "element vertex 10", "property float x",
             "property float y", "property float z", "end_header"]
    lines += [f"{i}.000001 {i}.000002 {i}.000003" for i in range(4)]
    path.write_text("\n".join(lines) + "\n")
    assert "truncated: header declares 10 vertices but the file holds 4" in read_error(path)


def test_ply_header_without_end(tmp_path):
    path = tmp_path / "noend.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n")
    assert "end_header" in read_error(path)


def test_ply_without_coordinates(tmp_path):
    path = tmp_path / "noz.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
                     b"property float x\nproperty float y\nend_header\n" + bytes(8))
    assert "no z property" in read_error(path)


def test_ply_with_zero_vertices(tmp_path):
    path = tmp_path / "zero.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                     b"property float y\nproperty float z\nend_header\n")
    assert "0 vertices" in read_error(path)


@pytest.mark.parametrize("ext", [".laz", ".las"])
def test_truncated_las(tmp_path, ext):
    path = tmp_path / f"cut{ext}"
    write_cloud(path, small_cloud(20_000))
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    message = read_error(path)
    assert "truncated" in message or "not a readable LAS/LAZ file" in message


def test_truncated_real_laz(tmp_path):
    data = (REAL / "autzen_trim.laz").read_bytes()
    path = tmp_path / "autzen_cut.laz"
    path.write_bytes(data[:len(data) // 3])
    read_error(path)


@pytest.mark.parametrize("ext", [".ply", ".xyz"])
def test_nan_coordinates_say_how_many_and_what_to_do(tmp_path, ext):
    cloud = small_cloud(10)
    cloud.xyz[[1, 4], 0] = np.nan
    cloud.xyz[7, 2] = np.inf
    path = tmp_path / f"nan{ext}"
    write_cloud(path, cloud)
    message = read_error(path)
    assert "3 of 10 points have NaN or infinite coordinates" in message
    assert "clean the file" in message


def test_nan_in_ascii_text(tmp_path):
    path = tmp_path / "nan.txt"
    path.write_text("1 2 3\nnan 2 3\n4 5 inf\n")
    assert "2 of 3 points have NaN" in read_error(path)


def test_absurd_coordinates(tmp_path):
    path = tmp_path / "far.xyz"
    path.write_text("1 2 3\n1e15 2 3\n")
    assert "not a position" in read_error(path)


def test_text_with_wrong_column_count(tmp_path):
    path = tmp_path / "four.xyz"
    path.write_text("1 2 3 4\n5 6 7 8\n")
    assert "this one has 4" in read_error(path)
    ragged = tmp_path / "ragged.xyz"
    ragged.write_text("1 2 3\n5 6\n")
    assert "malformed" in read_error(ragged)


def test_text_with_only_comments(tmp_path):
    path = tmp_path / "comments.xyz"
    path.write_text("# nothing here\n# at all\n")
    assert "holds no points" in read_error(path)


def _las_claiming(tmp_path, n_points: int, ext: str) -> Path:
    """A valid LAS 1.4 file whose header then claims ``n_points`` points."""
    path = tmp_path / f"liar{ext}"
    write_cloud(path, small_cloud(100))
    data = bytearray(path.read_bytes())
    data[247:255] = int(n_points).to_bytes(8, "little")  # LAS 1.4: 64-bit point count
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_header_claiming_a_trillion_points_is_refused_before_allocating(tmp_path, ext):
    path = _las_claiming(tmp_path, 10**12, ext)
    tracemalloc.start()
    try:
        message = read_error(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "header declares 1,000,000,000,000 points" in message
    assert peak < 50 * 2**20


def test_ply_header_claiming_a_trillion_vertices_is_refused(tmp_path):
    for fmt in ("binary_little_endian", "ascii"):
        path = tmp_path / f"liar_{fmt}.ply"
        path.write_bytes(f"ply\nformat {fmt} 1.0\nelement vertex 1000000000000\n"
                         "property float x\nproperty float y\nproperty float z\nend_header\n"
                         .encode() + bytes(120))
        assert "header declares 1,000,000,000,000 vertices" in read_error(path)


def test_las_with_zero_scale(tmp_path):
    path = tmp_path / "zero_scale.las"
    write_cloud(path, small_cloud(10))
    data = bytearray(path.read_bytes())
    data[131:139] = bytes(8)  # x scale = 0.0
    path.write_bytes(bytes(data))
    assert "invalid scale" in read_error(path)


def test_cloud_read_error_is_the_clis_input_error():
    # the CLI turns PirqaInputError into one line and exit code 2
    assert issubclass(CloudReadError, PirqaInputError)
