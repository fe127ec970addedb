from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class StructureCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    footprint: dict[str, Any] = Field(
        description="GeoJSON FeatureCollection with one LineString (wall) or Polygon "
                    "(building) Feature, in the site's CRS")
    expected_height_m: float | None = Field(default=None, gt=0, le=1000)
    notes: str | None = Field(default=None, max_length=10000)
    upload_id: str | None = Field(
        default=None, min_length=1, max_length=64,
        description="the upload whose top-down view the footprint was drawn on: a footprint "
                    "off its cloud is refused (422 footprint_outside_cloud)")


class StructuresImport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    footprints: dict[str, Any] = Field(
        description="GeoJSON FeatureCollection of up to 1000 structures, each Feature with a "
                    "'name' property (names must differ) and optionally expected_height_m, in "
                    "the site's CRS or one it declares (crs member), as `pirqa project "
                    "--footprint` reads them")
    upload_id: str | None = Field(
        default=None, min_length=1, max_length=64,
        description="the upload they were drawn on: a footprint off its cloud is refused "
                    "(422 footprint_outside_cloud)")


class StructureUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(default=None, min_length=1, max_length=200)
    footprint: dict[str, Any] | None = None
    expected_height_m: float | None = Field(default=None, gt=0, le=1000)
    notes: str | None = Field(default=None, max_length=10000)


class StructurePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    site_id: str
    name: str
    footprint: dict[str, Any]
    expected_height_m: float | None
    notes: str | None
    created_at: datetime
    updated_at: datetime
