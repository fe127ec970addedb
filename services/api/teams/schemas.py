from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class TeamCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=100)


class TeamPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    name: str
    created_at: datetime
    quota_storage_bytes: int | None = Field(description="bytes of uploads and artifacts; "
                                                        "null: no limit")
    quota_running_jobs: int | None = Field(description="jobs running at once; null: no limit")
    quota_queued_jobs: int | None = Field(description="jobs waiting at once; null: no limit")
    quota_job_points: int | None = Field(default=None, description=(
        "points one job may read (the installation's budget applies too); null: no limit"))


class TeamUpdate(BaseModel):
    """Quotas an operator sets on a team; null removes a limit, an absent field keeps it."""

    model_config = ConfigDict(extra="forbid")
    quota_storage_bytes: int | None = Field(default=None, ge=0, le=2**62)
    quota_running_jobs: int | None = Field(default=None, ge=0, le=1_000_000)
    quota_queued_jobs: int | None = Field(default=None, ge=0, le=1_000_000)
    quota_job_points: int | None = Field(default=None, ge=1, le=10**12)


class UsagePublic(BaseModel):
    team_id: str
    storage_bytes: int = Field(description="uploads not aborted plus artifacts")
    upload_bytes: int
    artifact_bytes: int
    queued_jobs: int
    running_jobs: int
    quota_storage_bytes: int | None
    quota_running_jobs: int | None
    quota_queued_jobs: int | None


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Literal["operator", "member", "viewer"]
    name: str | None = Field(default=None, max_length=100)
    expires_in_days: int | None = Field(default=None, ge=1, le=3650,
                                        description="the key stops working after this many "
                                                    "days; null: it does not expire")


class KeyRotate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    overlap_s: int = Field(default=0, ge=0, le=86400,
                           description="seconds the old key keeps working (0: it is revoked "
                                       "at once)")


class KeyPublic(BaseModel):
    """A key as listed: its prefix only, never the key."""

    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    name: str | None
    prefix: str
    role: str
    created_at: datetime
    expires_at: datetime | None
    last_used_at: datetime | None
    revoked_at: datetime | None
    rotated_from_id: str | None


class KeyCreated(KeyPublic):
    key: str = Field(description="the API key; it is shown this once and cannot be recovered")


class Me(BaseModel):
    team: TeamPublic
    key: KeyPublic
