"""Provenance that GIS tools read: the LAS synthetic bit, a described extra dimension, a
provenance-coloured GLB beside the true-colour one, no synthetic-data field in the outputs."""

from __future__ import annotations

import json
import struct

import laspy
import numpy as np
import pytest
import torch

from pirqa.complete import complete_structure, write_artifacts
from pirqa.io import read_cloud
from pirqa.mcop import parse_footprint
from pirqa.mesh import OBSERVED_COLOUR, RESTORED_COLOUR, read_glb_json
from pirqa.model import Generator, GeneratorConfig
from pirqa.synth import make_structure


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    torch.manual_seed(0)
    sample = make_structure("wall", seed=9131, n_points=40_000, height_m=2.0)
    assert "truth_index" in sample.input.extra  # the synthetic data carries its ground truth
    result = complete_structure(sample.input, parse_footprint(sample.footprint),
                                Generator(GeneratorConfig.named("tiny")), mesh_depth=6,
                                tile=256)
    out = tmp_path_factory.mktemp("provenance")
    return result, out, write_artifacts(result, out, model="untrained tiny")


def test_las_synthetic_bit_is_set_exactly_on_restored_points(done) -> None:
    result, out, _ = done
    las = laspy.read(out / "completed.laz")
    restored = result.cloud.extra["synthesised"].astype(bool)
    assert restored.any() and not restored.all()
    np.testing.assert_array_equal(np.asarray(las.synthetic).astype(bool), restored)
    dim = las.point_format.dimension_by_name("synthesised")
    assert dim.description.startswith("1 = restored")
    np.testing.assert_array_equal(np.asarray(las["synthesised"]).astype(bool), restored)
    # a PDAL/QGIS-style filter on the bit keeps exactly the evidence
    evidence = las.points[np.asarray(las.synthetic) == 0]
    n = len(result.observed)
    assert len(evidence) == n
    world = np.column_stack([evidence.x, evidence.y, evidence.z])
    assert np.abs(world - result.observed.world()).max() < 2e-3


def test_the_indexed_copy_the_viewer_streams_keeps_the_synthetic_bit(done) -> None:
    from pirqa.io.copc import is_copc

    result, out, paths = done
    assert is_copc(paths["completed.copc.laz"])
    copc = laspy.read(out / "completed.copc.laz")
    assert len(copc.points) == len(result.cloud)
    # the same points (COPC reorders them by octree node), each with its own flag
    from scipy.spatial import cKDTree

    restored = result.cloud.extra["synthesised"].astype(bool)
    theirs = np.column_stack([copc.x, copc.y, copc.z])
    distance, nearest = cKDTree(result.cloud.world()).query(theirs)
    assert distance.max() < 2e-3
    np.testing.assert_array_equal(np.asarray(copc.synthetic).astype(bool), restored[nearest])
    assert restored.sum() == np.asarray(copc.synthetic).sum() > 0


def test_no_synthetic_data_field_in_the_outputs(done) -> None:
    _, out, _ = done
    for name in ("completed.laz", "completed.ply"):
        assert "truth_index" not in read_cloud(out / name).extra, name
    las = laspy.read(out / "completed.laz")
    assert "truth_index" not in las.point_format.dimension_names
    assert b"truth_index" not in (out / "completed.ply").read_bytes()[:4000]


def _glb_vertex_colours(path) -> tuple[np.ndarray, np.ndarray]:
    data = path.read_bytes()
    gltf = read_glb_json(path)
    length = struct.unpack_from("<I", data, 12)[0]
    binary = data[20 + length + 8:]
    attrs = gltf["meshes"][0]["primitives"][0]["attributes"]

    def accessor(i: int, width: int) -> np.ndarray:
        acc = gltf["accessors"][i]
        view = gltf["bufferViews"][acc["bufferView"]]
        raw = binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
        return np.frombuffer(raw, np.float32).reshape(acc["count"], width)

    return accessor(attrs["COLOR_0"], 3), accessor(attrs["_SYNTHESISED"], 1)[:, 0]


def test_the_provenance_glb_colours_what_was_restored(done) -> None:
    result, out, paths = done
    assert {"mesh.glb", "mesh_provenance.glb"} <= set(paths)
    colours, restored = _glb_vertex_colours(out / "mesh_provenance.glb")
    assert 0 < restored.sum() < len(restored)
    np.testing.assert_allclose(colours[restored == 1], np.tile(RESTORED_COLOUR,
                                                               (int(restored.sum()), 1)))
    np.testing.assert_allclose(colours[restored == 0], np.tile(OBSERVED_COLOUR,
                                                               (int((restored == 0).sum()), 1)))
    true_colours, _ = _glb_vertex_colours(out / "mesh.glb")
    np.testing.assert_allclose(true_colours, np.clip(result.mesh.colors, 0, 1), atol=1e-6)
    assert read_glb_json(out / "mesh_provenance.glb")["asset"]["extras"]["colours"] == \
        "provenance"
    report = json.loads((out / "report.json").read_text())
    assert "orange = restored" in report["outputs"]["mesh_provenance.glb"]
    assert "true colours" in report["outputs"]["mesh.glb"]
    assert "synthetic" in report["outputs"]["completed.laz"]
