from __future__ import annotations

from datetime import datetime
from typing import Any
from urllib.parse import urlsplit

from pydantic import BaseModel, ConfigDict, Field, field_validator


class WebhookCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    url: str = Field(min_length=8, max_length=2000,
                     description="http(s) URL that gets a POST when one of the team's jobs ends")
    secret: str | None = Field(default=None, min_length=16, max_length=255,
                               description="the HMAC-SHA256 key of the signatures; made by "
                                           "the server (and shown once) when not given")
    description: str | None = Field(default=None, max_length=500)

    @field_validator("url")
    @classmethod
    def _http_url(cls, url: str) -> str:
        parts = urlsplit(url.strip())
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError("must be an http:// or https:// URL with a host")
        if parts.username or parts.password:
            raise ValueError("must not carry a user name or password; the body is signed")
        return url.strip()


class WebhookPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str
    url: str
    description: str | None
    active: bool
    created_at: datetime


class WebhookCreated(WebhookPublic):
    secret: str = Field(description="the signing key; it is not shown again")


class DeliveryPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    webhook_id: str
    job_id: str
    event: str
    state: str = Field(description="pending, delivered or failed (given up after the last try)")
    attempts: int
    next_attempt_at: datetime | None = Field(description="when the next try is due (pending)")
    last_status: int | None = Field(description="the receiver's last HTTP status")
    last_error: str | None
    created_at: datetime
    delivered_at: datetime | None
    payload: dict[str, Any]
