from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class ArtifactPublic(BaseModel):
    name: str
    content_type: str
    size_bytes: int
    sha256: str | None
    url: str = Field(description="a presigned download URL, valid until expires_at")
    expires_at: datetime
    created_at: datetime
