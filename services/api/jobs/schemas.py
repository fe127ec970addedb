from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["project", "complete", "train"]
    structure_id: str | None = Field(default=None, max_length=36)
    upload_id: str | None = Field(default=None, max_length=36)
    model_version_id: str | None = Field(default=None, max_length=36)
    params: dict[str, Any] | None = None


class JobPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    kind: str
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    stage: str | None
    progress: float = Field(ge=0, le=1)
    attempts: int
    max_attempts: int
    error: str | None = Field(description="what went wrong, as a sentence a user can act on")
    params: dict[str, Any]
    structure_id: str | None
    upload_id: str | None
    model_version_id: str | None = Field(
        description="the model version the job asked for or, once a completion ran, used")
    result: dict[str, Any] | None = Field(
        default=None, description="what the finished job reports: a completion's model_ref "
                                  "(a version id, or shipped:<sha256 prefix>)")
    idempotency_key: str | None
    created_at: datetime
    enqueued_at: datetime | None
    started_at: datetime | None
    heartbeat_at: datetime | None
    finished_at: datetime | None
