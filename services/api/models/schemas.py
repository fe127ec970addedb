from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict


class ModelVersionPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str | None
    name: str
    parent_id: str | None
    state: str
    metrics: dict[str, Any]
    manifest: dict[str, Any]
    job_id: str | None
    created_at: datetime
    promoted_at: datetime | None
    retired_at: datetime | None
