"""The MCOP camera model: footprints, projection, reprojection, previews (DESIGN.md §1)."""

from pirqa.mcop.footprint import (
    Footprint,
    crop_to_footprint,
    load_footprint,
    parse_footprint,
)
from pirqa.mcop.image import McopImage, PathLayout, load_mcop, save_mcop
from pirqa.mcop.project import project_cloud
from pirqa.mcop.reproject import reproject

__all__ = [
    "Footprint", "McopImage", "PathLayout", "crop_to_footprint", "load_footprint",
    "load_mcop", "parse_footprint", "project_cloud", "reproject", "save_mcop",
]
