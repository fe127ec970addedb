from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict


class AuditEventPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    team_id: str | None
    api_key_id: str | None
    actor: str | None
    action: str
    target_type: str | None
    target_id: str | None
    client_addr: str | None
    details: dict[str, Any]
    created_at: datetime
