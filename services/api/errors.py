"""Every error the API answers is JSON: ``{"error": {"code": ..., "message": ...}}``.

Services raise :class:`ApiError` subclasses or the library's :class:`PirqaInputError`; the
handlers installed by :func:`install_handlers` turn them (and FastAPI's own 404/405/422) into
that shape. Nothing else catches broad exceptions: an unexpected one is a 500 with a generic
message (its details go to the log, not to the client).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from pirqa.errors import PirqaInputError

log = logging.getLogger("pirqa.api")

CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
         405: "method_not_allowed", 409: "conflict", 411: "length_required",
         413: "too_large", 415: "unsupported_media_type", 422: "invalid", 429: "rate_limited",
         500: "internal", 503: "unavailable"}


class ApiError(Exception):
    """An error with an HTTP status, raised by services and answered as JSON."""

    status_code = 400

    def __init__(self, message: str, *, code: str | None = None, status_code: int | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        if status_code is not None:
            self.status_code = status_code
        self.code = code or CODES.get(self.status_code, "error")
        self.headers = headers


class NotFound(ApiError):
    status_code = 404


class Unauthorized(ApiError):
    status_code = 401


class Forbidden(ApiError):
    status_code = 403


class Conflict(ApiError):
    status_code = 409


class TooLarge(ApiError):
    status_code = 413


class Invalid(ApiError):
    status_code = 422


def not_found(kind: str, ident: str) -> NotFound:
    """The one answer for a row that does not exist *or belongs to another team*."""
    return NotFound(f"{kind} {ident} does not exist")


def error_body(status: int, message: str, code: str | None = None,
               **extra: Any) -> dict[str, Any]:
    return {"error": {"code": code or CODES.get(status, "error"), "message": message, **extra}}


def _status_of(exc: PirqaInputError) -> int:
    from pirqa.jobs import JobNotFoundError, JobStateError
    from pirqa.storage import ObjectNotFoundError

    if isinstance(exc, JobNotFoundError | ObjectNotFoundError):
        return 404
    if isinstance(exc, JobStateError):
        return 409
    return 422


def _describe(errors: list[dict[str, Any]]) -> str:
    parts = []
    for err in errors[:5]:
        where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(parts) + more


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(error_body(exc.status_code, exc.message, exc.code),
                            status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(PirqaInputError)
    async def _input_error(_request: Request, exc: PirqaInputError) -> JSONResponse:
        status = _status_of(exc)
        extra = {"source": exc.source} if exc.source else {}
        return JSONResponse(error_body(status, exc.message, **extra), status_code=status)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""),
                   "type": e.get("type", "")} for e in exc.errors()]
        if any(e["type"] == "json_invalid" for e in errors):  # not JSON at all: 400
            where = next(e for e in errors if e["type"] == "json_invalid")
            return JSONResponse(error_body(400, "the request body is not valid JSON ("
                                           f"{where['msg']}); send a JSON object", "bad_json"),
                                status_code=400)
        return JSONResponse(error_body(422, _describe(errors), "invalid", details=errors),
                            status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = "no such route; see /openapi.json for the routes this API offers"
        elif exc.status_code == 405:
            message = "this route does not accept that method; see /openapi.json"
        return JSONResponse(error_body(exc.status_code, message), status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(error_body(500, "internal error; the request was not completed, "
                                       "try again or report it"), status_code=500)


ERROR_SCHEMA = {
    "type": "object",
    "properties": {"error": {"type": "object", "properties": {
        "code": {"type": "string"}, "message": {"type": "string"}},
        "required": ["code", "message"]}},
    "required": ["error"],
}


# list routes page with limit/offset; an offset past this is refused (a 422, not a database
# error: PostgreSQL's OFFSET is a bigint)
MAX_OFFSET = 10**9

# what any authenticated route can answer: a body that does not parse, no valid key, a client
# over its failed-authentication limit
COMMON_ERRORS = (400, 401, 429)


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries for the error statuses a route can answer."""
    return {s: {"description": CODES.get(s, "error"),
                "content": {"application/json": {"schema": ERROR_SCHEMA}}} for s in statuses}
