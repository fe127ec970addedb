"""Every list answer is one page: ``{"items": [...], "total": N, "next": "/v1/...?offset=..."}``.

``total`` counts every row that matches the request's filters (on each page); ``next`` is the
path and query of the following page (the same filters, ``limit`` and the next ``offset``),
``null`` on the last one, and is sent as ``Link: <next>; rel="next"`` (RFC 8288) too. Pages
are windows by offset over a stable order (each list's order ends with its primary key), so a
row added while a client pages may shift a newest-first list by one: follow ``next`` for a
snapshot that is as old as each page, or filter by time (``since``) for a sync.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Generic, TypeVar

from fastapi import Depends, Query, Request, Response
from pydantic import BaseModel, Field
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from services.api.errors import MAX_OFFSET

T = TypeVar("T")

MAX_LIMIT = 1000


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int = Field(description="how many rows match the filters, all pages together")
    next: str | None = Field(description="path and query of the next page (same filters and "
                                         "limit), also sent as `Link: <...>; rel=\"next\"`; "
                                         "null on the last page")


@dataclass(frozen=True)
class Paging:
    """The window a list request asks for, and where to write the ``Link`` header."""

    request: Request
    response: Response
    limit: int
    offset: int

    def page(self, items: Sequence[Any], total: int) -> dict[str, Any]:
        """The answer for ``items`` (this window's rows) out of ``total``."""
        following = self.offset + len(items)
        nxt = None
        if items and following < total:
            url = self.request.url.include_query_params(limit=self.limit, offset=following)
            nxt = f"{url.path}?{url.query}"
            self.response.headers["Link"] = f'<{nxt}>; rel="next"'
        return {"items": list(items), "total": total, "next": nxt}

    def rows(self, session: Session, stmt: Select, present: Callable[[Any], Any] | None = None
             ) -> dict[str, Any]:
        """Run an ordered ``select`` for this window and count all its rows."""
        total = session.scalar(select(func.count()).select_from(stmt.order_by(None).subquery()))
        rows = list(session.scalars(stmt.limit(self.limit).offset(self.offset)))
        return self.page([present(r) for r in rows] if present else rows, int(total or 0))

    def window(self, items: Sequence[Any]) -> dict[str, Any]:
        """The page of an in-memory list (a list that is short by nature)."""
        return self.page(items[self.offset:self.offset + self.limit], len(items))


def _paging(request: Request, response: Response,
            limit: Annotated[int, Query(ge=1, le=MAX_LIMIT,
                                        description="rows per page")] = 100,
            offset: Annotated[int, Query(ge=0, le=MAX_OFFSET,
                                         description="rows to skip; follow `next` instead of "
                                                     "counting")] = 0) -> Paging:
    return Paging(request=request, response=response, limit=limit, offset=offset)


PagingDep = Annotated[Paging, Depends(_paging)]

LINK_HEADER = {200: {"headers": {"Link": {
    "description": "`<path?query>; rel=\"next\"` while there is a next page (the body's `next`)",
    "schema": {"type": "string"}}}}}
