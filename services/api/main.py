"""The API application: ``create_app(settings)``; ``pirqa serve`` runs it with uvicorn."""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import re
from collections.abc import AsyncIterator
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.responses import JSONResponse
from sqlalchemy import Engine

import pirqa
from pirqa import redact
from pirqa.config import Settings, get_settings
from pirqa.db import make_engine, make_sessionmaker
from pirqa.storage import ObjectStore, store_from_settings
from services.api import blobs, health, ratelimit
from services.api.artifacts.routes import router as artifacts_router
from services.api.audit.routes import router as audit_router
from services.api.deps import refuse_unknown_query
from services.api.errors import error_body, install_handlers
from services.api.jobs.events import router as job_events_router
from services.api.jobs.routes import router as jobs_router
from services.api.models.routes import router as models_router
from services.api.sites.routes import router as sites_router
from services.api.structures.routes import router as structures_router
from services.api.teams.routes import router as teams_router
from services.api.uploads.routes import router as uploads_router
from services.api.web import routes as web
from services.api.webhooks import dispatcher as webhook_dispatcher
from services.api.webhooks.routes import router as webhooks_router
from services.api.webhooks.targets import AllowList, system_resolver

log = logging.getLogger("pirqa.api")

# JSON bodies are parsed in memory: keep them small (a footprint is a few kB)
MAX_JSON_BODY = 16 * 1024 * 1024
# these stream raw bodies and check their length themselves
RAW_BODY_ROUTES = re.compile(r"^/v1/(uploads/[^/]+/parts/\d+|blobs/.*)$")


class RequestSanitiser:
    """The API's door for hostile input, in front of every route (one place, so a new route
    is covered): NUL and control characters in the path or the query, and in any string of
    a JSON body (keys included), and NaN/Infinity among its numbers, are a 422 naming the
    place; a body over ``limit`` bytes is a 413 (raw-body routes check their own length).
    Nothing of such a request reaches a route or the database (on PostgreSQL a NUL was a
    500). See :mod:`pirqa.sanitize`."""

    def __init__(self, app: Any, *, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        problem = _url_problem(scope)
        if problem:
            await _refuse(scope, receive, send, 422, problem)
            return
        if RAW_BODY_ROUTES.match(scope["path"]):
            await self.app(scope, receive, send)
            return
        message = (f"the request body is larger than {self.limit} bytes; send files as "
                   "uploads (POST /v1/uploads)")
        declared = dict(scope.get("headers") or ()).get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.limit:
            await _refuse(scope, receive, send, 413, message)
            return
        chunks: list[bytes] = []
        seen = 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":  # the client went away
                return
            chunk = msg.get("body", b"")
            seen += len(chunk)
            if seen > self.limit:
                await _refuse(scope, receive, send, 413, message)
                return
            chunks.append(chunk)
            if not msg.get("more_body"):
                break
        body = b"".join(chunks)
        problem = _body_problem(body)
        if problem:
            await _refuse(scope, receive, send, 422, problem)
            return
        replayed = False

        async def replay() -> Any:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)


def _url_problem(scope: Any) -> str | None:
    from urllib.parse import parse_qsl

    from pirqa.sanitize import text_problem

    problem = text_problem(scope["path"], where="the path")
    if problem:
        return problem
    query = scope.get("query_string", b"").decode("latin-1")
    for name, value in parse_qsl(query, keep_blank_values=True):
        problem = (text_problem(name, where="a query parameter's name")
                   or text_problem(value, where=f"query parameter {name!r}"))
        if problem:
            return problem
    return None


def _body_problem(body: bytes) -> str | None:
    import json

    from pirqa.sanitize import json_problem

    if not body.strip():
        return None
    try:
        document = json.loads(body)
    except (ValueError, RecursionError):  # not JSON: the route's own parsing answers
        return None
    return json_problem(document, where="body")


async def _refuse(scope: Any, receive: Any, send: Any, status: int, message: str) -> None:
    await JSONResponse(error_body(status, message), status_code=status)(scope, receive, send)


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    # everything built at start-up (modules, the app, its routes) lives as long as the
    # process: move it out of the collector's sight, so that full collections under load
    # walk only what requests made (shorter pauses in the latency tail)
    gc.collect()
    gc.freeze()
    async with webhook_dispatcher.running(app):
        yield


# where a created resource can be read: (POST path, Location template of its "id")
CREATED_AT = [
    (re.compile(r"^/v1/sites$"), "/v1/sites/{id}"),
    (re.compile(r"^/v1/sites/[^/]+/structures$"), "/v1/structures/{id}"),
    (re.compile(r"^/v1/uploads$"), "/v1/uploads/{id}"),
    (re.compile(r"^/v1/teams$"), "/v1/teams/{id}"),
    (re.compile(r"^/v1/webhooks$"), "/v1/webhooks/{id}"),
    # a key has no page of its own: its team's list of keys
    (re.compile(r"^/v1/teams/([^/]+)/keys$"), "/v1/teams/{0}/keys"),
    (re.compile(r"^/v1/keys/[^/]+/rotate$"), "/v1/keys"),
]


class CreatedLocation:
    """Add ``Location`` to every 201 that lacks one, from the created resource's ``id``."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        template, groups = None, ()
        if scope["type"] == "http" and scope["method"] == "POST":
            for rx, t in CREATED_AT:
                if m := rx.match(scope["path"]):
                    template, groups = t, m.groups()
                    break
        if template is None:
            await self.app(scope, receive, send)
            return
        held: dict[str, Any] = {}
        chunks: list[bytes] = []

        async def located(message: Any) -> None:
            if message["type"] == "http.response.start":
                headers = message.get("headers") or []
                if message["status"] != 201 or any(k.lower() == b"location" for k, _ in headers):
                    await send(message)
                    return
                held["start"] = message
                return
            if "start" not in held or message["type"] != "http.response.body":
                await send(message)
                return
            chunks.append(message.get("body", b""))
            if message.get("more_body"):
                return
            body = b"".join(chunks)
            start = held.pop("start")
            with contextlib.suppress(ValueError, TypeError, KeyError, AttributeError):
                where = template.format(*groups, id=json.loads(body)["id"])
                start = {**start, "headers": [*start.get("headers", []),
                                              (b"location", where.encode())]}
            await send(start)
            await send({"type": "http.response.body", "body": body, "more_body": False})

        await self.app(scope, receive, located)


def create_app(settings: Settings | None = None, *, store: ObjectStore | None = None,
               engine: Engine | None = None) -> FastAPI:
    """Build the API for ``settings`` (default: the process's); ``store``/``engine`` override
    the ones the settings describe (tests pass their own)."""
    settings = settings or get_settings()
    # /docs and /redoc are the web package's own pages (their assets are local, not a CDN's)
    app = FastAPI(title="Pirqa", version=pirqa.__version__, lifespan=_lifespan,
                  docs_url=None, redoc_url=None, dependencies=[Depends(refuse_unknown_query)],
                  description="Restore eroded archaeological structures in point clouds. "
                              "Authenticate with `Authorization: Bearer <API key>` "
                              "(the Authorize button here).")
    app.state.settings = settings
    app.state.engine = engine or make_engine(settings.database_url, **_pool(settings))
    app.state.sessionmaker = make_sessionmaker(app.state.engine)
    app.state.read_sessionmaker = make_sessionmaker(_reading(app.state.engine))
    app.state.store = store or store_from_settings(settings)
    # where webhooks may post (services/api/webhooks/targets.py); the resolver is the
    # system's, replaceable (a test stands in for DNS answers that change)
    app.state.webhook_allow = AllowList.parse(settings.webhook_allow_hosts)
    app.state.resolve_host = system_resolver
    app.state.auth_limiter = ratelimit.from_settings(settings)
    redact.install()
    install_handlers(app)
    # the event stream before the jobs' routes: /v1/jobs/{job_id} would take "events"
    for router in (teams_router, sites_router, structures_router, uploads_router,
                   job_events_router, jobs_router,
                   artifacts_router, models_router, audit_router, webhooks_router, blobs.router,
                   health.router):
        app.include_router(router)
    web.install(app, settings)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(RequestSanitiser, limit=MAX_JSON_BODY)
    app.add_middleware(CreatedLocation)
    _connect_queue(settings)
    _instrument(app, settings)
    return app


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document plus the Bearer scheme, on every route that checks a key (those
    that can answer 401), so Swagger UI's Authorize button sends the key."""
    if app.openapi_schema is None:
        from fastapi.openapi.utils import get_openapi

        doc = get_openapi(title=app.title, version=app.version, description=app.description,
                          routes=app.routes)
        doc.setdefault("components", {})["securitySchemes"] = {"bearer": {
            "type": "http", "scheme": "bearer",
            "description": "an API key from 'pirqa admin create-key'"}}
        for ops in doc.get("paths", {}).values():
            for op in ops.values():
                if isinstance(op, dict) and "401" in op.get("responses", {}):
                    op["security"] = [{"bearer": []}]
        app.openapi_schema = doc
    return app.openapi_schema


def _reading(engine: Engine) -> Engine:
    """The engine that GET requests use: on PostgreSQL the same pool in autocommit mode, so
    that a read costs its queries and nothing else (no BEGIN and ROLLBACK round trips; a
    rare write there, such as a key's last-used time, commits by itself)."""
    if engine.dialect.name != "postgresql":
        return engine
    return engine.execution_options(isolation_level="AUTOCOMMIT")


def _pool(settings: Settings) -> dict[str, Any]:
    """Connection pool sizes for PostgreSQL (SQLite keeps SQLAlchemy's own)."""
    if settings.database_url.startswith("sqlite"):
        return {}
    return {"pool_size": settings.db_pool_size,
            "max_overflow": max(0, settings.db_max_overflow)}


def _connect_queue(settings: Settings) -> None:
    from pirqa.queue.app import configure

    configure(settings)


def _instrument(app: FastAPI, settings: Settings) -> None:
    from pirqa import metrics
    from pirqa.queue.broker import queue_depths

    metrics.instrument_app(app, queue_depth=lambda: queue_depths(settings))
