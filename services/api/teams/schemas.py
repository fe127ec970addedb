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


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Literal["operator", "member", "viewer"]
    name: str | None = Field(default=None, max_length=100)


class KeyPublic(BaseModel):
    """A key as listed: its prefix only, never the key."""

    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    name: str | None
    prefix: str
    role: str
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None


class KeyCreated(KeyPublic):
    key: str = Field(description="the API key; it is shown this once and cannot be recovered")


class Me(BaseModel):
    team: TeamPublic
    key: KeyPublic
