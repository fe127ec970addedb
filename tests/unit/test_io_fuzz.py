"""Reader fuzzing: random and mutated PLY/LAS/LAZ/XYZ bytes give a valid cloud or CloudReadError.

Never another exception, never a hang (hypothesis deadline per example), and memory bounded
by the file's size and the reading chunk: a header that claims 10^12 points is refused
before anything is allocated.
"""

from __future__ import annotations

import itertools
import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError
from pirqa.io import read_cloud, write_cloud

REAL = Path(__file__).resolve().parents[1] / "data" / "real"
# a few dozen cases per test in the suite; PIRQA_FUZZ_EXAMPLES=5000 for a long campaign
FUZZ = settings(max_examples=int(os.environ.get("PIRQA_FUZZ_EXAMPLES", "60")), deadline=3_000,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
_names = itertools.count()


def seed_cloud(n: int = 60) -> PointCloud:
    rng = np.random.default_rng(0)
    world = np.round([700_000.0, 8_500_000.0, 3_000.0] + rng.uniform(0, 3, (n, 3)), 3)
    return PointCloud.from_world(world, colors=rng.random((n, 3)), crs="EPSG:32718",
                                 extra={"synthesised": rng.integers(0, 2, n).astype(np.uint8),
                                        "shadow": rng.random(n) < 0.2})


def _ascii_ply(cloud: PointCloud) -> bytes:
    world = cloud.world()
    rgb = np.round(cloud.colors * 255).astype(int)
    head = ("ply\nformat ascii 1.0\ncomment crs EPSG:32718\nelement vertex {}\n"
            "property double x\nproperty double y\nproperty double z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
            "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    rows = "".join(f"{x:.3f} {y:.3f} {z:.3f} {r} {g} {b}\n"
                   for (x, y, z), (r, g, b) in zip(world, rgb, strict=True))
    return (head.format(len(world)) + rows).encode()


def _big_endian_ply(cloud: PointCloud) -> bytes:
    dtype = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", ">u2"),
                      ("green", ">u2"), ("blue", ">u2"), ("q", ">f8")])
    table = np.zeros(len(cloud), dtype)
    for k, c in enumerate("xyz"):
        table[c] = cloud.xyz[:, k]
    for k, c in enumerate(("red", "green", "blue")):
        table[c] = np.round(cloud.colors[:, k] * 65535)
    head = (f"ply\nformat binary_big_endian 1.0\nelement vertex {len(cloud)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty ushort red\n"
            "property ushort green\nproperty ushort blue\nproperty double q\nend_header\n")
    return head.encode() + table.tobytes()


@pytest.fixture(scope="module")
def seeds(tmp_path_factory) -> dict[str, bytes]:
    """Small valid files of every format, the starting points of the mutations."""
    folder = tmp_path_factory.mktemp("seeds")
    cloud = seed_cloud()
    out = {}
    for ext in (".ply", ".las", ".laz", ".xyz"):
        write_cloud(folder / f"seed{ext}", cloud)
        out[ext] = (folder / f"seed{ext}").read_bytes()
    out[".ply-ascii"] = _ascii_ply(cloud)
    out[".ply-be"] = _big_endian_ply(cloud)
    out[".txt"] = b"# x, y, z, r, g, b\n" + b"".join(
        f"{x:.3f}, {y:.3f}, {z:.3f}, 10, 200, 30\n".encode() for x, y, z in cloud.world()[:20])
    # the first 40 kB of a real LAZ: a real header and VLRs, then a cut compressed stream
    out[".laz-real"] = (REAL / "autzen_trim.laz").read_bytes()[:40_000]
    return out


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def read_fuzzed(folder: Path, data: bytes, ext: str) -> PointCloud | None:
    """Read ``data`` as a ``ext`` file: a valid cloud, or None after a CloudReadError."""
    path = folder / f"case{next(_names)}{ext}"
    path.write_bytes(data)
    tracemalloc.start()
    try:
        cloud = read_cloud(path, chunk_points=4_096)
    except CloudReadError as exc:
        assert str(path) in str(exc)  # the message names the file
        cloud = None
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        path.unlink()
    # memory bounded by the file size and the chunk, whatever the header claims
    assert peak < 64 * len(data) + 24 * 2**20, f"{peak / 2**20:.0f} MiB for {len(data)} bytes"
    if cloud is not None:
        assert_valid(cloud)
    return cloud


def assert_valid(cloud: PointCloud) -> None:
    n = len(cloud)
    assert n > 0
    assert cloud.xyz.dtype == np.float32 and cloud.xyz.shape == (n, 3)
    assert np.isfinite(cloud.xyz).all() and np.isfinite(cloud.origin).all()
    assert np.isfinite(cloud.world()).all()
    if cloud.colors is not None:
        assert cloud.colors.shape == (n, 3)
        assert np.isfinite(cloud.colors).all()
        assert cloud.colors.min() >= 0 and cloud.colors.max() <= 1
    for values in cloud.extra.values():
        assert len(values) == n


# ----------------------------------------------------------------------------- random bytes

EXTENSIONS = [".ply", ".las", ".laz", ".xyz", ".txt", ".xyzrgb"]
MAGIC = [b"", b"ply\n", b"ply\nformat ascii 1.0\n", b"ply\nformat binary_little_endian 1.0\n",
         b"LASF", b"LASF\x00\x00\x00\x00", b"1 2 3\n", b"# crs EPSG:4326\n"]


@FUZZ
@given(ext=st.sampled_from(EXTENSIONS), magic=st.sampled_from(MAGIC),
       body=st.binary(max_size=2_048))
def test_random_bytes(fuzz_dir, ext, magic, body):
    read_fuzzed(fuzz_dir, magic + body, ext)


TEXT_TOKENS = ["1", "-2.5", "3e2", "nan", "inf", "-inf", "1e308", "1e999", "0x10", ",", " ",
               "\t", "\n", "\r\n", "#", "# crs x", "ply", "end_header", "element vertex 9",
               "property float x", "format ascii 1.0", "\x00", "é", "255", "256", "-1"]


@FUZZ
@given(ext=st.sampled_from([".xyz", ".txt", ".xyzrgb", ".ply"]),
       tokens=st.lists(st.sampled_from(TEXT_TOKENS), max_size=80))
def test_random_text(fuzz_dir, ext, tokens):
    read_fuzzed(fuzz_dir, "".join(tokens).encode("utf-8"), ext)


# ----------------------------------------------------------------------------- mutated files

EXTREME = [0, 1, 0x7F, 0xFF, 0xFFFF, 2**31 - 1, 2**31, 2**32 - 1, 2**63, 2**64 - 1, 10**12]


@st.composite
def mutations(draw, data: bytes, header_bytes: int = 400) -> bytes:
    data = bytearray(data)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "byte", "int", "truncate", "insert", "delete"]))
        if not data:
            data += draw(st.binary(min_size=1, max_size=16))
            continue
        # most damage goes to the header, where lengths and counts live
        limit = min(len(data), header_bytes) if draw(st.booleans()) else len(data)
        pos = draw(st.integers(0, limit - 1))
        if op == "flip":
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte":
            data[pos] = draw(st.integers(0, 255))
        elif op == "int":
            size = draw(st.sampled_from([1, 2, 4, 8]))
            value = draw(st.sampled_from(EXTREME) | st.integers(0, 2**64 - 1))
            data[pos:pos + size] = (value % 2 ** (8 * size)).to_bytes(size, "little")
        elif op == "truncate":
            del data[pos:]
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=32))
        else:
            del data[pos:pos + draw(st.integers(1, 64))]
    return bytes(data)


SEED_EXT = {".ply": ".ply", ".ply-ascii": ".ply", ".ply-be": ".ply", ".las": ".las",
            ".laz": ".laz", ".laz-real": ".laz", ".xyz": ".xyz", ".txt": ".txt"}


@pytest.mark.parametrize("seed_name", sorted(SEED_EXT))
def test_mutated_files(seeds, fuzz_dir, seed_name):
    ext = SEED_EXT[seed_name]
    assert seed_name == ".laz-real" or read_fuzzed(fuzz_dir, seeds[seed_name], ext) is not None

    @FUZZ
    @given(data=mutations(seeds[seed_name]))
    def check(data):
        read_fuzzed(fuzz_dir, data, ext)

    check()


# ----------------------------------------------------------------------------- absurd counts


@FUZZ
@given(count=st.sampled_from([10**12, 2**63, 2**64 - 1]) | st.integers(10**7, 2**64 - 1),
       ext=st.sampled_from([".las", ".laz"]))
def test_las_header_claiming_absurd_counts_is_refused_before_allocating(seeds, fuzz_dir, count,
                                                                          ext):
    data = bytearray(seeds[ext])
    data[247:255] = count.to_bytes(8, "little")  # LAS 1.4: the 64-bit number of points
    path = fuzz_dir / f"claim{next(_names)}{ext}"
    path.write_bytes(bytes(data))
    tracemalloc.start()
    try:
        with pytest.raises(CloudReadError, match=f"header declares {count:,} points"):
            read_cloud(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20


@FUZZ
@given(count=st.sampled_from([10**12, 2**63]) | st.integers(10**6, 10**30),
       seed_name=st.sampled_from([".ply", ".ply-ascii", ".ply-be"]))
def test_ply_header_claiming_absurd_counts_is_refused_before_allocating(seeds, fuzz_dir, count,
                                                                          seed_name):
    text = seeds[seed_name]
    start = text.index(b"element vertex ") + len(b"element vertex ")
    end = text.index(b"\n", start)
    data = text[:start] + str(count).encode() + text[end:]
    path = fuzz_dir / f"claim{next(_names)}.ply"
    path.write_bytes(data)
    tracemalloc.start()
    try:
        with pytest.raises(CloudReadError, match=f"header declares {count:,} vertices"):
            read_cloud(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20
