"""The points budget (issue 15, finding 2): a decompression bomb is refused from its header.

A LAZ file of millions of identical points is a few tens of KB on disk and hundreds of MB
once decoded; the readers check the header's count against ``max_points`` before they decode
a point, so the memory of a refused read stays tiny (measured with tracemalloc, which sees
NumPy's allocations).
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import laspy
import numpy as np
import pytest

import pirqa.io.las  # noqa: F401  (read_cloud loads it lazily: loaded here, the peak is the read's)
from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError
from pirqa.io import read_cloud, write_cloud

BOMB_POINTS = 3_000_000
BUDGET = 1_000_000
MiB = 2**20


def _bomb(path: Path, n: int = BOMB_POINTS, version: str = "1.4") -> Path:
    header = laspy.LasHeader(point_format=3, version=version)
    header.scales, header.offsets = [0.001] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x = las.y = las.z = np.zeros(n)
    las.write(path)
    return path


def _peak(fn) -> tuple[object, float]:
    tracemalloc.start()
    try:
        try:
            result: object = fn()
        except CloudReadError as exc:
            result = exc
        return result, tracemalloc.get_traced_memory()[1] / MiB
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("version", ["1.4", "1.2"])
def test_a_laz_bomb_is_refused_from_its_header_in_little_memory(tmp_path, version) -> None:
    bomb = _bomb(tmp_path / "bomb.laz", version=version)
    assert bomb.stat().st_size < 100_000  # 3 M points in a few tens of KB
    refused, peak = _peak(lambda: read_cloud(bomb, max_points=BUDGET))
    assert isinstance(refused, CloudReadError)
    message = str(refused)
    assert "3,000,000 points" in message and "budget of 1,000,000" in message
    assert "bomb.laz" in message and "PIRQA_MAX_JOB_POINTS" in message
    assert peak < 1.0, f"a refused bomb took {peak:.1f} MiB"


def test_without_a_budget_the_same_file_takes_hundreds_of_mib(tmp_path) -> None:
    """What the budget saves: decoding the bomb allocates about 70 B a point."""
    bomb = _bomb(tmp_path / "bomb.laz")
    cloud, peak = _peak(lambda: read_cloud(bomb))
    assert isinstance(cloud, PointCloud) and len(cloud) == BOMB_POINTS
    assert peak > 100, peak


def test_a_file_within_the_budget_reads_as_before(tmp_path) -> None:
    bomb = _bomb(tmp_path / "small.laz", n=5000)
    assert len(read_cloud(bomb, max_points=5000)) == 5000


def _cloud(n: int) -> PointCloud:
    rng = np.random.default_rng(0)
    return PointCloud.from_world(rng.uniform(0, 10, (n, 3)),
                                 colors=rng.uniform(0, 1, (n, 3)).astype(np.float32))


@pytest.mark.parametrize("ext", [".ply", ".xyz", ".las"])
def test_every_reader_stops_at_the_budget(tmp_path, ext) -> None:
    path = tmp_path / f"cloud{ext}"
    write_cloud(path, _cloud(2000))
    with pytest.raises(CloudReadError, match="budget of 1,999 points"):
        read_cloud(path, max_points=1999)
    assert len(read_cloud(path, max_points=2000)) == 2000


def test_a_ply_header_that_declares_a_bomb_is_refused_before_mapping(tmp_path) -> None:
    path = tmp_path / "bomb.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\n"
                     b"property float x\nproperty float y\nproperty float z\nend_header\n"
                     + bytes(12 * 10))
    refused, peak = _peak(lambda: read_cloud(path, max_points=BUDGET))
    assert isinstance(refused, CloudReadError) and "4,000,000,000 points" in str(refused)
    assert peak < 2.0
