from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field


class UploadCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    filename: str = Field(min_length=1, max_length=255)
    size_bytes: int = Field(gt=0, description="the file's exact size")
    sha256: str = Field(pattern=r"^[0-9a-fA-F]{64}$", description="hex sha256 of the whole file")


class UploadPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    filename: str
    size_bytes: int
    sha256: str
    part_size: int = Field(description="every part but the last has exactly this many bytes")
    part_count: int
    parts_received: list[int] = Field(description="parts received through the API so far")
    state: str
    created_at: datetime
    committed_at: datetime | None
    preview_state: str | None = Field(
        None, description="the top-down preview rendered at commit: pending, ready or failed "
                          "(a file that is not a readable cloud); see /preview")
    preview_error: str | None = Field(None, description="why the preview failed")


class PartPublic(BaseModel):
    n: int
    size_bytes: int
    sha256: str | None
    etag: str


class PresignedPart(BaseModel):
    n: int
    method: str = "PUT"
    url: str
    size_bytes: int = Field(description="the part must have exactly this many bytes")
    expires_at: datetime


class PreviewPublic(BaseModel):
    """An upload's top-down view: row 0 of the image is its north edge; pixel (row, col)
    covers x0 + col * cell_size .. and y1 - row * cell_size .. of ``extent``."""

    upload_id: str
    state: str = Field(description="pending, ready or failed")
    error: str | None = Field(None, description="why the cloud could not be read")
    image_url: str | None = Field(None, description="the PNG (same authorisation), when ready")
    width: int | None = None
    height: int | None = None
    cell_size: float | None = Field(None, description="world units a pixel covers")
    extent: list[float] | None = Field(None, description="x0, y0, x1, y1 the image covers")
    cloud_bounds: list[float] | None = Field(None, description="x0, y0, x1, y1 of the points")
    z_range: list[float] | None = None
    points: int | None = Field(None, description="points in the cloud")
    points_drawn: int | None = Field(None, description="points read to draw it (a COPC "
                                                       "survey: its coarse levels)")
    crs: str | None = None
