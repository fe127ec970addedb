"""The top-down view of an upload: every format read chunk by chunk, the raster against a
slow reference, its georeferencing, bounded memory, COPC read to its coarse levels only, and
files that are not clouds refused with a sentence."""

from __future__ import annotations

import io
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from pirqa.cloud import PointCloud
from pirqa.errors import CloudReadError, PirqaInputError
from pirqa.io import copc, read_cloud, write_cloud
from pirqa.io.chunks import open_chunks
from pirqa.synth import make_structure
from pirqa.topdown import TopDown, TopDownGrid, render_topdown, topdown_reference

UTM = np.array([500_000.0, 8_500_000.0, 3_400.0])  # UTM-sized coordinates keep millimetres


@pytest.fixture(scope="module")
def wall() -> PointCloud:
    sample = make_structure("wall", 11, n_points=60_000, height_m=2.0)
    return PointCloud.from_world(sample.input.world(), colors=sample.input.colors,
                                 crs="EPSG:32718")


@pytest.mark.parametrize("ext", [".ply", ".las", ".laz", ".xyz"])
def test_every_format_gives_every_point_once_in_small_chunks(wall, tmp_path: Path, ext) -> None:
    path = tmp_path / f"wall{ext}"
    write_cloud(path, wall)
    chunked = open_chunks(path, chunk_points=7_000)
    chunks = list(chunked.chunks())
    assert len(chunks) >= len(wall) // 7_000 >= 2
    assert max(len(c.world) for c in chunks) <= 7_000
    world = np.concatenate([c.world for c in chunks])
    colors = np.concatenate([c.colors for c in chunks])
    whole = read_cloud(path)
    assert chunked.count == len(whole) == len(world)
    # the same multiset of points and colours as the whole-file reader's
    a = np.concatenate([world, colors], axis=1)
    b = np.concatenate([whole.world(), whole.colors.astype(np.float64)], axis=1)
    a, b = a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])]
    np.testing.assert_allclose(a[:, :3], b[:, :3], atol=2e-3)  # LAS keeps millimetres
    np.testing.assert_allclose(a[:, 3:], b[:, 3:], atol=1 / 255 + 1e-6)
    np.testing.assert_allclose(chunked.lo, whole.world().min(axis=0), atol=2e-3)
    np.testing.assert_allclose(chunked.hi, whole.world().max(axis=0), atol=2e-3)
    assert chunked.has_colors


def test_the_raster_is_the_highest_point_of_each_cell(wall) -> None:
    world = wall.world()
    lo, hi = world.min(axis=0), world.max(axis=0)
    grid = TopDownGrid.around(lo, hi, max_px=96)
    view = TopDown(grid)
    for a in range(0, len(world), 5_000):  # chunks: a cell's top may come from any of them
        view.add(world[a:a + 5_000], wall.colors[a:a + 5_000])
    np.testing.assert_array_equal(view.top, topdown_reference(world, None, grid))
    # the colour of a filled cell is that of one of its highest points
    cells = grid.cells(world[:, 0], world[:, 1])
    rgb = np.rint(wall.colors * 255).astype(np.uint8)
    for k in np.flatnonzero(np.isfinite(view.top))[::37]:
        highest = (cells == k) & (world[:, 2] == view.top[k])
        assert (rgb[highest] == view.rgb[k]).all(axis=1).any()
    rgba = view.image(fill_gaps=False)
    assert rgba.shape == (grid.height, grid.width, 4)
    assert ((rgba[..., 3] == 255) == np.isfinite(view.top).reshape(rgba.shape[:2])).all()


def test_the_grid_is_georeferenced_north_up() -> None:
    grid = TopDownGrid.around([100.0, 200.0], [110.0, 205.0], max_px=100)
    assert (grid.width, grid.height, grid.cell) == (100, 50, 0.1)
    assert grid.extent == pytest.approx((100.0, 200.0, 110.0, 205.0))
    view = TopDown(grid)
    # a point near the north-west corner lands in row 0, col 0; the south-east in the last
    view.add(np.array([[100.01, 204.99, 1.0], [109.99, 200.01, 2.0]]))
    assert view.top[0] == 1.0 and view.top[-1] == 2.0
    rgba = view.image(fill_gaps=False)
    assert rgba[0, 0, 3] == 255 and rgba[-1, -1, 3] == 255 and rgba[0, -1, 3] == 0
    # no colours: a height ramp, higher is redder
    assert rgba[-1, -1, 0] > rgba[0, 0, 0]


def test_gaps_between_sparse_points_are_filled_but_not_across_the_edges() -> None:
    grid = TopDownGrid.around([0.0, 0.0], [10.0, 10.0], max_px=10)
    view = TopDown(grid)
    view.add(np.array([[0.5, 9.5, 1.0], [2.5, 9.5, 1.0]]), np.ones((2, 3)) * 0.5)
    rgba = view.image()
    assert rgba[0, 1, 3] == 255  # between the two points
    assert rgba[0, 9, 3] == 0  # not wrapped around from column 0
    assert rgba[9, 0, 3] == 0  # not wrapped around from row 0


def test_memory_stays_bounded_by_the_chunk_not_the_cloud(tmp_path: Path) -> None:
    n = 2_000_000
    rng = np.random.default_rng(0)
    world = rng.uniform(0, 100, size=(n, 3)) + UTM
    path = tmp_path / "survey.laz"
    write_cloud(path, PointCloud.from_world(world, colors=rng.uniform(0, 1, (n, 3)).astype(
        np.float32), crs="EPSG:32718"))
    del world
    tracemalloc.start()
    chunked = open_chunks(path, chunk_points=100_000)
    view = render_topdown(chunked.lo, chunked.hi, chunked.chunks(), max_px=512)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert view.points == n
    # the whole cloud as float64 xyz alone is 48 MB; the raster and a chunk are a few
    print(f"\npeak traced memory for a {n:,}-point LAZ preview: {peak / 2**20:.1f} MiB")
    assert peak < 40 * 2**20, peak


def test_copc_reads_only_the_coarse_levels(wall, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    n = 300_000
    world = rng.uniform(0, 60, size=(n, 3)) + UTM
    world[:, 2] = UTM[2] + rng.uniform(0, 1, n)
    source = tmp_path / "site.laz"
    write_cloud(source, PointCloud.from_world(world, colors=np.full((n, 3), 0.5, np.float32),
                                              crs="EPSG:32718"))
    target = tmp_path / "site.copc.laz"
    copc.index_copc(source, target, node_points=5_000)
    fine = open_chunks(target)
    assert sum(len(c.world) for c in fine.chunks()) == n
    coarse = open_chunks(target, resolution=1.0)
    drawn = sum(len(c.world) for c in coarse.chunks())
    assert drawn < n / 2, drawn  # a 60 m survey at 1 m cells needs a few thousand points
    assert coarse.count == n
    view = render_topdown(coarse.lo, coarse.hi, coarse.chunks(), max_px=60)
    assert (view.rgba[..., 3] == 255).mean() > 0.95  # and still covers the survey


@pytest.mark.parametrize(("name", "content", "says"), [
    ("notes.ply", b"field notes, not a cloud\n", "not a PLY file"),
    ("notes.laz", b"field notes, not a cloud\n", "not a LAS/LAZ file"),
    ("notes.xyz", b"field notes, not a cloud\n", "malformed text cloud"),
    ("photo.jpg", b"\xff\xd8\xff\xe0 not a cloud", "not a point cloud Pirqa reads"),
    ("cut.las", b"LASF" + b"\0" * 100, "truncated"),
])
def test_files_that_are_not_clouds_are_refused(tmp_path: Path, name, content, says) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(CloudReadError, match=says):
        chunked = open_chunks(path, name=name)
        list(chunked.chunks())


def test_a_degenerate_box_is_refused() -> None:
    with pytest.raises(PirqaInputError, match="no usable extent"):
        TopDownGrid.around([1.0, 1.0], [0.0, 0.0])


def test_the_preview_of_a_copc_upload_fetches_only_its_coarse_nodes(tmp_path: Path) -> None:
    """The worker's read of a stored COPC survey: range requests for the levels a 64-pixel
    view needs, never the whole object."""
    from contextlib import contextmanager

    from PIL import Image

    from pirqa.db import Base, Team, Upload, make_engine, make_sessionmaker
    from pirqa.storage import LocalStore
    from pirqa.worker.preview import render_upload_preview

    class CountingStore(LocalStore):
        ranged = 0

        def get_range(self, key, offset, length):
            data = super().get_range(key, offset, length)
            CountingStore.ranged += len(data)
            return data

        def get_file(self, key, path):
            raise AssertionError("a COPC upload must not be downloaded whole")

    rng = np.random.default_rng(3)
    n = 300_000
    world = np.column_stack([rng.uniform(0, 80, n), rng.uniform(0, 50, n),
                             rng.uniform(0, 2, n)]) + UTM
    source, target = tmp_path / "site.laz", tmp_path / "site.copc.laz"
    write_cloud(source, PointCloud.from_world(world, colors=np.full((n, 3), 0.5, np.float32),
                                              crs="EPSG:32718"))
    copc.index_copc(source, target, node_points=4_000)
    store = CountingStore(tmp_path / "objects", secret_key="k")
    key = "teams/t/uploads/u/site.copc.laz"
    store.put_file(key, target)
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    Base.metadata.create_all(engine)
    sessions = make_sessionmaker(engine)

    @contextmanager
    def scope():
        with sessions() as session:
            yield session

    with scope() as session:
        session.add(Team(id="t", name="t"))
        session.add(Upload(id="u", team_id="t", filename="site.copc.laz", size_bytes=1,
                           sha256="0" * 64, part_size=1, state="committed", object_key=key))
        session.commit()
    meta = render_upload_preview(scope, store, "u", max_px=64)
    size = target.stat().st_size
    print(f"\nCOPC preview: {CountingStore.ranged:,} of {size:,} bytes fetched, "
          f"{meta['points_drawn']:,} of {n:,} points drawn")
    assert CountingStore.ranged < 0.5 * size
    assert meta["points_drawn"] < n / 4 and meta["points"] == n
    image = Image.open(io.BytesIO(store.get_bytes(meta["key"])))
    assert image.size == (meta["width"], meta["height"]) and max(image.size) == 64
    with scope() as session:
        row = session.get(Upload, "u")
        assert row.preview_state == "ready" and row.preview["cloud_bounds"] == meta[
            "cloud_bounds"]
