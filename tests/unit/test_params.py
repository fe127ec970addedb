"""The job contract: one params model per kind, the same guide forms as the command line."""

from __future__ import annotations

import argparse

import pytest

from pirqa.errors import PirqaInputError
from pirqa.params import (
    JOB_KINDS,
    PARAMS,
    CompleteParams,
    ProjectParams,
    guide_value,
    parse_params,
    stored_params,
)


def test_kinds_are_defined_once() -> None:
    from pirqa.db import JOB_KINDS as db_kinds
    from pirqa.queue import JOB_TASKS

    assert JOB_KINDS == ("project", "complete", "train", "index") == db_kinds == tuple(PARAMS)
    assert tuple(JOB_TASKS) == JOB_KINDS


def test_defaults_of_each_kind() -> None:
    p = parse_params("project", {})
    assert (p.pixel_size, p.height_px, p.camera_distance, p.crop_buffer_m, p.guide_height) == (
        None, None, 0.25, 1.5, None)  # the image's size: chosen to hold the guide
    c = parse_params("complete", None)
    assert (c.method, c.adapt_minutes, c.min_observed, c.mesh, c.mesh_depth, c.tile) == (
        "model", 3.0, 0.10, True, 9, 1024)
    assert parse_params("train", {}).steps == 2000
    assert parse_params("index", {}).node_points == 50_000


def test_the_index_default_is_the_cli_s() -> None:
    from pirqa.io.copc import NODE_POINTS
    from pirqa.params import DEFAULT_NODE_POINTS

    assert DEFAULT_NODE_POINTS == NODE_POINTS
    with pytest.raises(PirqaInputError, match="greater than or equal to 100"):
        parse_params("index", {"node_points": 10})


@pytest.mark.parametrize(("text", "value"), [
    ("2.5", 2.5), (" 1.2, 1.5 ,2 ", [1.2, 1.5, 2.0]), ('{"height_m": 3}', 3.0),
    ('{"per_metre": [1, 2]}', {"per_metre": [1.0, 2.0]}),
    ('{"outline": [[0, 1], [5, 2.5]]}', {"outline": [[0.0, 1.0], [5.0, 2.5]]}),
    ("[1, 2]", [1.0, 2.0]),
])
def test_the_guide_takes_the_command_lines_forms(text: str, value) -> None:
    from pirqa.commands._args import guide

    assert guide_value(text) == value == guide(text)
    # the JSON value of each form is accepted as is, and the stored value is stable
    stored = stored_params(ProjectParams(guide_height=text))
    assert stored == {"guide_height": value}
    assert parse_params("project", stored).guide_height == value


@pytest.mark.parametrize("bad", ["tall", "", "0.01", "1,500", '{"height": 2}', "[]",
                                 '{"outline": [[2, 1], [1, 2]]}', '{"outline": [[0, 1]]}',
                                 "{not json"])
def test_a_bad_guide_is_named_the_same_on_both_sides(bad: str) -> None:
    from pirqa.commands._args import guide

    with pytest.raises(PirqaInputError) as err:
        parse_params("complete", {"guide_height": bad})
    assert err.value.source == "params.guide_height"
    with pytest.raises(argparse.ArgumentTypeError):
        guide(bad)


@pytest.mark.parametrize(("kind", "params", "source"), [
    ("project", {"pixel_size": 0.0001}, "params.pixel_size"),
    ("project", {"pixel_size": True}, "params.pixel_size"),
    ("project", {"height_px": 100.5}, "params.height_px"),
    ("project", {"guide": 2}, "params.guide"),
    ("complete", {"mesh": 1}, "params.mesh"),
    ("complete", {"adapt_minutes": float("nan")}, "params.adapt_minutes"),
    ("complete", {"min_observed": -0.1}, "params.min_observed"),
    ("complete", {"method": "lama"}, "params.method"),
    ("train", {"init_from": ""}, "params.init_from"),
])
def test_bad_params_are_named(kind: str, params: dict, source: str) -> None:
    with pytest.raises(PirqaInputError) as err:
        parse_params(kind, params)
    assert err.value.source == source


def test_an_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(PirqaInputError) as err:
        parse_params("complete", {"guide": 2.0})
    assert "guide_height" in err.value.message and "min_observed" in err.value.message


def test_stored_params_keep_only_what_the_client_set() -> None:
    assert stored_params(CompleteParams(method="telea")) == {"method": "telea"}
    assert stored_params(None) == {}
    with pytest.raises(PirqaInputError) as err:
        parse_params("paint", {})
    assert err.value.source == "kind"
