"""``GET /healthz``: the database answers and the object store is reachable."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import text

from services.api.errors import error_body

router = APIRouter(tags=["health"])
log = logging.getLogger("pirqa.api")


@router.get("/healthz")
def healthz(request: Request) -> JSONResponse:
    """200 when the database and the object store answer, else 503 naming what is down."""
    state = request.app.state
    checks: dict[str, str] = {}
    try:
        with state.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        checks["database"] = "ok"
    except Exception as exc:  # noqa: BLE001 - a health check reports, it does not raise
        log.warning("health: database: %s", exc)
        checks["database"] = "unreachable"
    try:
        state.store.check()
        checks["store"] = "ok"
    except Exception as exc:  # noqa: BLE001
        log.warning("health: store: %s", exc)
        checks["store"] = "unreachable"
    if all(v == "ok" for v in checks.values()):
        return JSONResponse({"status": "ok", **checks})
    down = ", ".join(k for k, v in checks.items() if v != "ok")
    return JSONResponse(error_body(503, f"not ready: {down} unreachable", checks=checks),
                        status_code=503)
