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
