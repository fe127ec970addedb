"""The image holds the guide: rows or pixel size are chosen so the whole guided height fits,
and a size the user set that cannot hold it is refused; never a silent cut."""

from __future__ import annotations

import numpy as np
import pytest

from pirqa.errors import PirqaInputError
from pirqa.mcop import parse_footprint, project_cloud
from pirqa.mcop.camera import turn_shape
from pirqa.mcop.project import AUTO_MAX_HEIGHT_PX, guide_fits, held_height, size_image
from pirqa.synth import make_structure


@pytest.fixture(scope="module")
def wall():
    sample = make_structure("wall", seed=5, n_points=40_000, height_m=3.0)
    return sample.input, parse_footprint(sample.footprint)


def turns_at_guide(image) -> bool:
    """Every column's first turn is the row of its own guide height (nothing clipped)."""
    first = np.argmax(image.rotation > 0, axis=0)
    return bool(np.array_equal(first, np.rint((image.guide - image.pixel_size / 2)
                                              / image.pixel_size)))


def test_a_short_wall_keeps_the_standard_size(wall):
    cloud, fp = wall
    image = project_cloud(cloud, fp, guide=2.0)
    assert (image.pixel_size, image.height) == (0.02, 256)
    assert image.meta["image_size"]["chosen"] == "pixel_size+height_px"
    assert turns_at_guide(image)


def test_a_tall_guide_gets_more_rows_at_the_default_pixel(wall):
    cloud, fp = wall
    image = project_cloud(cloud, fp, guide=12.0)  # the 384 rows of old cut this at ~6 m
    assert image.pixel_size == 0.02 and image.height == 704
    assert turns_at_guide(image)
    assert np.abs(image.rotation.sum(axis=0) - np.pi).max() < 1e-4


def test_a_very_tall_guide_coarsens_the_pixel(wall):
    cloud, fp = wall
    image = project_cloud(cloud, fp, guide=30.0)
    assert image.height == AUTO_MAX_HEIGHT_PX and 0.02 < image.pixel_size <= 0.04
    assert turns_at_guide(image)


def test_the_unset_size_is_chosen(wall):
    cloud, fp = wall
    rows = project_cloud(cloud, fp, guide=12.0, pixel_size=0.03)
    assert rows.pixel_size == 0.03 and rows.meta["image_size"]["chosen"] == "height_px"
    assert rows.height == 512 and turns_at_guide(rows)
    pixel = project_cloud(cloud, fp, guide=12.0, height_px=512)
    assert pixel.height == 512 and pixel.meta["image_size"]["chosen"] == "pixel_size"
    assert 0.02 < pixel.pixel_size <= 0.03 and turns_at_guide(pixel)
    given = project_cloud(cloud, fp, guide=12.0, pixel_size=0.03, height_px=512)
    assert given.meta["image_size"]["chosen"] == "given" and turns_at_guide(given)


def test_both_sizes_set_and_too_small_is_one_clear_error(wall):
    cloud, fp = wall
    with pytest.raises(PirqaInputError) as err:
        project_cloud(cloud, fp, guide=12.0, pixel_size=0.02, height_px=384)
    text = str(err.value)
    assert err.value.source == "--height-px" and "\n" not in text
    assert "12.00 m" in text and "384 rows of 0.02 m hold" in text
    assert "--height-px 704" in text and "--pixel-size 0.0" in text
    # the fixes it names work
    assert project_cloud(cloud, fp, guide=12.0, pixel_size=0.02, height_px=704).height == 704


def test_size_image_fixes_hold_the_guide():
    """The suggested and chosen sizes really hold the guide (the pure sizing rule)."""
    for top in (0.5, 2.0, 5.9, 6.1, 12.0, 20.0):
        shape = turn_shape(pixel_size=0.02, camera_distance=0.25, top_width=0.8)
        size = size_image(top, pixel_size=0.02, height_px=None, pixel_size_given=False,
                          shape=shape, camera_distance=0.25, top_width=0.8)
        shape = turn_shape(pixel_size=size.pixel_size, camera_distance=0.25, top_width=0.8)
        assert guide_fits(top, pixel_size=size.pixel_size, height_px=size.height_px,
                          shape=shape)
        assert held_height(pixel_size=size.pixel_size, height_px=size.height_px,
                           shape=shape) >= top
        for rows in (256, 384, 512):
            shape = turn_shape(pixel_size=0.02, camera_distance=0.25, top_width=0.8)
            size = size_image(top, pixel_size=0.02, height_px=rows, pixel_size_given=False,
                              shape=shape, camera_distance=0.25, top_width=0.8)
            assert size.height_px == rows
            shape = turn_shape(pixel_size=size.pixel_size, camera_distance=0.25,
                               top_width=0.8)
            assert guide_fits(top, pixel_size=size.pixel_size, height_px=rows, shape=shape)


def test_a_guide_no_image_can_hold_is_refused():
    shape = turn_shape(pixel_size=0.02, camera_distance=0.25, top_width=0.8)
    with pytest.raises(PirqaInputError, match="more than the 4096"):
        size_image(200.0, pixel_size=0.02, height_px=None, pixel_size_given=True, shape=shape,
                   camera_distance=0.25, top_width=0.8)
    with pytest.raises(PirqaInputError, match="check the guide"):
        size_image(1e9, pixel_size=0.02, height_px=None, pixel_size_given=False, shape=shape,
                   camera_distance=0.25, top_width=0.8)


def test_pirqa_project_chooses_the_pixel_it_was_not_given(tmp_path):
    """`pirqa project --height-px 256` under a 12 m guide: the pixel it was not given is chosen
    to hold the guide (its default of 0.02 m counted as set once, and the command failed)."""
    import json

    from pirqa.cli import main
    from pirqa.io import write_cloud
    from pirqa.mcop import load_mcop

    sample = make_structure("wall", seed=5, n_points=40_000, height_m=3.0)
    write_cloud(tmp_path / "wall.ply", sample.input)
    (tmp_path / "wall.geojson").write_text(json.dumps(sample.footprint))
    out = tmp_path / "wall.npz"
    assert main(["project", str(tmp_path / "wall.ply"), "--footprint",
                 str(tmp_path / "wall.geojson"), "--out", str(out), "--guide-height", "12",
                 "--height-px", "256"]) == 0
    image = load_mcop(out)
    assert image.height == 256 and image.pixel_size > 0.02
    assert image.meta["image_size"]["chosen"] == "pixel_size" and turns_at_guide(image)
    # a pixel the user does give is kept, and one that cannot hold the guide is refused
    assert main(["project", str(tmp_path / "wall.ply"), "--footprint",
                 str(tmp_path / "wall.geojson"), "--out", str(tmp_path / "no.npz"),
                 "--guide-height", "12", "--height-px", "256", "--pixel-size", "0.02"]) == 2
    assert not (tmp_path / "no.npz").exists()
