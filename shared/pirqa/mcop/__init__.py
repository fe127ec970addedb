"""The MCOP camera model: footprints, projection, reprojection, previews (DESIGN.md §1).

The names below are loaded on first use, so that importing a light submodule (such as
:mod:`pirqa.mcop.footprint`, which the COPC reader checks bounds with) does not load the
projection's compiled kernels and SciPy."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pirqa.mcop.footprint import (
        Footprint,
        crop_to_footprint,
        load_footprint,
        parse_footprint,
    )
    from pirqa.mcop.image import McopImage, PathLayout, load_mcop, save_mcop
    from pirqa.mcop.project import project_cloud
    from pirqa.mcop.reproject import reproject

_HOME = {"Footprint": "footprint", "crop_to_footprint": "footprint",
         "load_footprint": "footprint", "parse_footprint": "footprint",
         "McopImage": "image", "PathLayout": "image", "load_mcop": "image",
         "save_mcop": "image", "project_cloud": "project", "reproject": "reproject"}

__all__ = [
    "Footprint", "McopImage", "PathLayout", "crop_to_footprint", "load_footprint",
    "load_mcop", "parse_footprint", "project_cloud", "reproject", "save_mcop",
]


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'pirqa.mcop' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"pirqa.mcop.{home}"), name)
    globals()[name] = value
    return value
