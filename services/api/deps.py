"""Dependencies as ``Annotated`` aliases, so that routes stay short.

:class:`Principal` (who calls) is the auth service's; it is re-exported here for the routes.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import replace
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from pirqa.config import Settings
from pirqa.storage import ObjectStore
from services.api.auth import service as auth
from services.api.auth.service import Principal
from services.api.errors import ApiError, Forbidden, Invalid, Unauthorized

# Dependencies that do no I/O are ``async def``: FastAPI runs a plain ``def`` dependency in
# a worker thread, and every such hop costs a thread hand-over and a turn at the GIL, which
# under load adds up to more than the work. Only what talks to the database runs in threads.


async def get_session(request: Request) -> AsyncIterator[Session]:
    """A session for the request (made here without I/O; its connection is taken on first
    use, in the route's thread), closed in a worker thread afterwards. GET and HEAD get
    the reading session (autocommit on PostgreSQL)."""
    state = request.app.state
    reads = request.method in ("GET", "HEAD") and hasattr(state, "read_sessionmaker")
    session = (state.read_sessionmaker if reads else state.sessionmaker)()
    try:
        yield session
    except BaseException:
        await run_in_threadpool(session.rollback)
        raise
    finally:
        await run_in_threadpool(session.close)


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> ObjectStore:
    return request.app.state.store


def _query_names(dependant: Any) -> set[str]:
    """The query parameters a route (and every dependency it uses) declares."""
    names = {p.alias for p in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names


_QUERY_NAMES: dict[int, frozenset[str]] = {}


async def refuse_unknown_query(request: Request) -> None:
    """422 for a query parameter the route does not take (a misspelt filter would otherwise
    be ignored in silence and return everything)."""
    if not request.query_params:
        return
    route = request.scope.get("route")
    dependant = getattr(route, "dependant", None)
    if dependant is None or not request.url.path.startswith("/v1/"):
        return
    allowed = _QUERY_NAMES.get(id(route))
    if allowed is None:
        allowed = _QUERY_NAMES.setdefault(id(route), frozenset(_query_names(dependant)))
    unknown = sorted(set(request.query_params) - allowed)
    if unknown:
        raise Invalid(f"unknown query parameter(s) {', '.join(unknown)}; this route takes "
                      f"{', '.join(sorted(allowed)) or 'none'}")


SessionDep = Annotated[Session, Depends(get_session)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StoreDep = Annotated[ObjectStore, Depends(get_store)]


def client_address(request: Request) -> str:
    """The caller's address (uvicorn puts the proxy's X-Forwarded-For here when trusted)."""
    return request.client.host if request.client is not None else "unknown"


def current_key(request: Request, session: SessionDep) -> Principal:
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if not header.strip():
        raise Unauthorized("send an API key as 'Authorization: Bearer <key>'",
                           headers={"WWW-Authenticate": "Bearer"})
    addr = client_address(request)
    limiter = request.app.state.auth_limiter
    wait = limiter.blocked(addr)
    if wait is not None:
        raise ApiError(f"too many failed authentications from {addr}; try again in {wait} s",
                       status_code=429, headers={"Retry-After": str(wait)})
    principal = None
    if scheme.lower() == "bearer" and token.strip():
        principal = auth.authenticate(session, token=token.strip())
    if principal is None:
        limiter.failed(addr)
        if scheme.lower() != "bearer" or not token.strip():
            raise Unauthorized("send an API key as 'Authorization: Bearer <key>'",
                               headers={"WWW-Authenticate": "Bearer"})
        raise Unauthorized("the API key is unknown, revoked or expired; ask an operator for "
                           "a new one", headers={"WWW-Authenticate": "Bearer"})
    return replace(principal, client_addr=addr)


CurrentKey = Annotated[Principal, Depends(current_key)]


def require_writer(key: Principal) -> None:
    """Raise 403 for a read-only key (call it after the row lookup, so others' rows stay 404)."""
    if not key.can_write:
        raise Forbidden(f"this key has the role {key.role!r}, which can only read; use a "
                        "member or operator key to change data")


def require_operator(key: Principal) -> None:
    if not key.is_operator:
        raise Forbidden(f"this needs an operator key; this key has the role {key.role!r}")


async def writer_key(key: CurrentKey) -> Principal:
    require_writer(key)
    return key


async def operator_key(key: CurrentKey) -> Principal:
    require_operator(key)
    return key


WriterKey = Annotated[Principal, Depends(writer_key)]
OperatorKey = Annotated[Principal, Depends(operator_key)]

__all__ = ["CurrentKey", "OperatorKey", "Principal", "SessionDep", "SettingsDep", "StoreDep",
           "WriterKey", "client_address", "require_operator", "require_writer"]
