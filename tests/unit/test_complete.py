"""Completion pipeline: provenance, artifacts and formats (with an untrained tiny model)."""

import json

import numpy as np
import pytest
import torch

from pirqa.complete import complete_structure, write_artifacts
from pirqa.io import read_cloud
from pirqa.mcop import parse_footprint
from pirqa.mesh import read_glb_json
from pirqa.model import Generator, GeneratorConfig
from pirqa.synth import make_structure


@pytest.fixture(scope="module")
def completion(tmp_path_factory):
    torch.manual_seed(0)
    generator = Generator(GeneratorConfig.named("tiny"))
    sample = make_structure("wall", seed=9101, n_points=60_000, height_m=2.0)
    fp = parse_footprint(sample.footprint)
    stages = []
    result = complete_structure(sample.input, fp, generator, mesh_depth=7, tile=256,
                                progress=lambda s, f: stages.append((s, f)))
    out = tmp_path_factory.mktemp("done")
    paths = write_artifacts(result, out, model="untrained tiny")
    return sample, result, out, paths, stages


def test_observed_points_are_kept_unchanged(completion):
    _, result, _, _, _ = completion
    obs, cloud = result.observed, result.cloud
    n = len(obs)
    assert np.array_equal(cloud.xyz[:n], obs.xyz)
    assert np.array_equal(cloud.colors[:n], obs.colors)
    assert np.allclose(cloud.origin, obs.origin)
    flags = cloud.extra["synthesised"]
    assert not flags[:n].any() and flags[n:].all() and len(cloud) > n


def test_synthesised_points_do_not_overlap_evidence(completion):
    from scipy.spatial import cKDTree

    _, result, _, _, _ = completion
    n = len(result.observed)
    dist, _ = cKDTree(result.observed.xyz).query(result.cloud.xyz[n:])
    assert dist.min() >= 1.5 * result.image_in.pixel_size - 1e-6


def test_progress_reaches_each_stage_in_order(completion):
    *_, stages = completion
    assert [s for s, _ in stages] == ["crop", "project", "inpaint", "reproject", "mesh"]
    fractions = [f for _, f in stages]
    assert fractions == sorted(fractions)


def test_artifacts_parse_and_keep_provenance(completion):
    sample, result, out, paths, _ = completion
    assert {"completed.ply", "completed.laz", "mesh.ply", "mesh.glb", "input.mcop.npz",
            "output.mcop.npz", "before_after.png", "report.json"} <= set(paths)
    for name in ("completed.ply", "completed.laz"):
        back = read_cloud(out / name)
        assert len(back) == len(result.cloud)
        np.testing.assert_array_equal(back.extra["synthesised"].astype(np.uint8),
                                      result.cloud.extra["synthesised"])
        assert np.abs(back.world() - result.cloud.world()).max() < 2e-3
    assert read_cloud(out / "completed.laz").crs is not None
    gltf = read_glb_json(out / "mesh.glb")
    attrs = gltf["meshes"][0]["primitives"][0]["attributes"]
    assert {"POSITION", "COLOR_0", "_SYNTHESISED"} <= set(attrs)
    mesh = result.mesh
    assert len(mesh.faces) > 1000 and 0 < mesh.synthesised.sum() < len(mesh.vertices)
    header = (out / "mesh.ply").read_bytes()[:600].decode("ascii", "replace")
    assert "property uchar synthesised" in header and "element face" in header
    report = json.loads((out / "report.json").read_text())
    assert report["points_observed"] == len(result.observed)
    assert report["points_synthesised"] == len(result.cloud) - len(result.observed)
    # trimmed, not ballooning: the mesh stays within a few cm of the points' extent
    lo = result.cloud.xyz.min(axis=0) - 0.1
    hi = result.cloud.xyz.max(axis=0) + 0.1
    assert np.all(mesh.vertices >= lo) and np.all(mesh.vertices <= hi)


def test_before_after_picture_has_three_bands(completion):
    from PIL import Image

    _, result, out, _, _ = completion
    pic = Image.open(out / "before_after.png")
    assert pic.width == result.image_in.width
    assert pic.height == 3 * result.image_in.height + 12


def test_target_height_sets_the_restored_height():
    torch.manual_seed(0)
    generator = Generator(GeneratorConfig.named("tiny"))
    sample = make_structure("wall", seed=9102, n_points=40_000, height_m=2.0)
    fp = parse_footprint(sample.footprint)
    tops = {}
    for target in (2.0, 2.8):  # 4 cm pixels: a quarter of the default's to inpaint
        result = complete_structure(sample.input, fp, generator, guide=target, mesh=False,
                                    tile=256, pixel_size=0.04)
        assert np.allclose(result.image_out.guide, target)
        assert np.array_equal(result.image_out.rotation, result.image_in.rotation)
        flags = result.cloud.extra["synthesised"].astype(bool)
        ground = float(np.median(result.image_in.ground))
        tops[target] = float(np.quantile(result.cloud.xyz[flags, 2], 0.98)) - ground
    assert tops[2.8] - tops[2.0] == pytest.approx(0.8, abs=0.15)
    assert tops[2.0] == pytest.approx(2.0, abs=0.35)


def test_nothing_is_restored_past_the_ends_of_a_wall(completion):
    import shapely

    sample, result, _, _, _ = completion
    fp = parse_footprint(sample.footprint)
    line = shapely.LineString(fp.coords)
    half = sample.footprint["features"][0]["properties"]["thickness_m"] / 2
    flags = result.cloud.extra["synthesised"].astype(bool)
    xy = result.cloud.world()[flags][:, :2]
    dist = shapely.distance(line, shapely.points(xy))
    # the columns run 1 m past each end of the wall; a restored point there would lie up
    # to a metre from the centre line, while the faces and the top lie within about half
    # the thickness of it
    assert np.quantile(dist, 0.999) < half + 0.3
