"""The same ObjectStore checks on both backends: LocalStore and S3Store on real SeaweedFS."""

from __future__ import annotations

import io
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest
from fixtures_services import seaweed  # noqa: F401 - fixture

from pirqa.storage import LocalStore, ObjectNotFoundError, S3Store

pytestmark = pytest.mark.integration


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path):
    if request.param == "local":
        return LocalStore(tmp_path / "objects", secret_key="k")
    server = request.getfixturevalue("seaweed")
    return S3Store(endpoint=server.endpoint, access_key=server.access_key,
                   secret_key=server.secret_key, bucket="pirqa-store-" + uuid.uuid4().hex[:8])


def test_objects_round_trip(store, tmp_path) -> None:
    p = f"teams/{uuid.uuid4().hex}/"
    big = bytes(range(256)) * 8192  # 2 MiB, more than one chunk
    store.put_bytes(p + "a.bin", big, content_type="application/x-test")
    src = tmp_path / "b.png"
    src.write_bytes(b"\x89PNG")
    store.put_file(p + "jobs/j/b.png", src)
    info = store.stat(p + "a.bin")
    assert (info.size, info.content_type) == (len(big), "application/x-test")
    assert store.stat(p + "jobs/j/b.png").content_type == "image/png"
    with store.open_stream(p + "a.bin") as f:
        assert f.read(4) == big[:4]
    store.get_file(p + "a.bin", tmp_path / "out.bin")
    assert (tmp_path / "out.bin").read_bytes() == big
    assert [i.key for i in store.list(p)] == [p + "a.bin", p + "jobs/j/b.png"]
    assert store.delete_prefix(p + "jobs/") == 1
    store.delete(p + "a.bin")
    assert store.list(p) == [] and not store.exists(p + "a.bin")
    for call in (lambda: store.stat(p + "a.bin"), lambda: store.get_bytes(p + "a.bin")):
        with pytest.raises(ObjectNotFoundError):
            call()


def test_multipart_and_presigned_urls(store) -> None:
    key = f"teams/{uuid.uuid4().hex}/uploads/u/c.ply"
    n1 = b"a" * store.min_part_size
    uid = store.create_multipart(key)
    p1 = store.upload_part(key, uid, 1, io.BytesIO(n1), len(n1))
    p2 = store.upload_part(key, uid, 2, io.BytesIO(b"tail"), 4)
    assert [(p.n, p.size) for p in store.list_parts(key, uid)] == [(1, len(n1)), (2, 4)]
    info = store.complete_multipart(key, uid, [p1, p2])
    assert info.size == len(n1) + 4 and store.get_bytes(key)[-4:] == b"tail"
    uid2 = store.create_multipart(key + ".2")
    store.abort_multipart(key + ".2", uid2)
    with pytest.raises(ObjectNotFoundError):
        store.list_parts(key + ".2", uid2)
    if isinstance(store, S3Store):  # the local store's URLs are served by the API (tested there)
        assert httpx.get(store.presign_get(key, 60)).content[-4:] == b"tail"
        put = store.presign_put(key + ".direct", 60, size=6)
        assert httpx.put(put, content=b"direct").status_code == 200
        assert store.get_bytes(key + ".direct") == b"direct"
    store.check()


def test_a_copc_structure_is_read_by_range_requests(store, tmp_path) -> None:
    """A structure's bounds out of a COPC survey in the store, without downloading it."""
    from pirqa.io import read_cloud
    from pirqa.io.copc import COPC_HEAD_BYTES, index_copc, is_copc_head, read_copc
    from pirqa.storage import RangedObject

    scan = Path("/work/shared/data/real/autzen_trim.laz")
    if not scan.is_file():
        pytest.skip("the real scans are not on this machine")
    site = tmp_path / "site.copc.laz"
    index_copc(scan, site, node_points=2_000)
    key = "team-t/uploads/u1/site.copc.laz"
    store.put_file(key, site)
    assert store.get_range(key, 0, 4) == b"LASF"
    assert store.get_range(key, site.stat().st_size - 3, 100) == site.read_bytes()[-3:]
    assert is_copc_head(store.get_range(key, 0, COPC_HEAD_BYTES))
    whole = read_cloud(scan).world()
    lo, hi = whole.min(axis=0), whole.max(axis=0)
    box = (lo[0], lo[1], lo[0] + (hi[0] - lo[0]) / 4, lo[1] + (hi[1] - lo[1]) / 4)
    ranged = RangedObject(store, key)
    part = read_copc(io.BufferedReader(ranged, buffer_size=1 << 14), box, name="site.copc.laz")
    local = read_copc(site, box)
    np.testing.assert_array_equal(part.world(), local.world())
    inside = ((whole[:, 0] >= box[0]) & (whole[:, 0] <= box[2]) & (whole[:, 1] >= box[1])
              & (whole[:, 1] <= box[3]))
    assert len(part) == int(inside.sum()) > 0
    assert part.crs == local.crs and part.crs
    # only the nodes that meet the box came over the wire
    assert ranged.bytes_read < 0.35 * site.stat().st_size, (ranged.bytes_read, ranged.requests)
