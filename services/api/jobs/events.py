"""``GET /v1/jobs/events``: one server-sent-event stream of the team's job changes.

The web app opens one stream for all the jobs it shows, instead of polling each job. The API
reads the team's live jobs (queued, running, or created/finished since the last look) once per
``interval`` in one query and sends each job whose state, stage, progress, attempts or error
changed since it last sent it, as ``event: job`` with the job's public JSON. A comment line
every ``keepalive`` seconds keeps proxies from closing an idle stream. The stream holds no
database connection between looks.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from datetime import datetime, timedelta
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy import or_, select

from pirqa.db import Job, utcnow
from services.api.deps import CurrentKey, SessionDep, SettingsDep
from services.api.errors import COMMON_ERRORS, error_responses
from services.api.jobs.schemas import JobPublic

router = APIRouter(tags=["jobs"], responses=error_responses(*COMMON_ERRORS))

ACTIVE = ("queued", "running")
# a job that changed just before a look is caught by the next one (clocks of API and workers
# differ by a little; the snapshot comparison drops what was already sent)
SLACK = timedelta(seconds=5)


def changed_jobs(session: Any, *, team_id: str, since: datetime) -> list[Job]:
    """The team's jobs that may have changed since ``since``: live ones and recent ones."""
    recent = since - SLACK
    stmt = select(Job).where(Job.team_id == team_id, or_(
        Job.state.in_(ACTIVE), Job.finished_at >= recent, Job.created_at >= recent))
    return list(session.scalars(stmt.order_by(Job.created_at)))


def _fingerprint(job: JobPublic) -> tuple[Any, ...]:
    return (job.state, job.stage, job.progress, job.attempts, job.error, job.finished_at)


def sse(event: str, data: str, *, ident: str | None = None) -> str:
    """One server-sent event (``data`` must be one line: JSON is)."""
    head = f"id: {ident}\n" if ident else ""
    return f"{head}event: {event}\ndata: {data}\n\n"


async def job_events(request: Request, *, team_id: str, interval: float, keepalive: float,
                     max_s: float) -> AsyncIterator[str]:
    sessionmaker = request.app.state.read_sessionmaker
    sent: dict[str, tuple[Any, ...]] = {}
    since = utcnow() - timedelta(minutes=1)
    started = last_write = time.monotonic()
    yield f"retry: {int(interval * 1000) + 1000}\n\n"

    def look(since: datetime) -> list[JobPublic]:
        with sessionmaker() as session:
            return [JobPublic.model_validate(j)
                    for j in changed_jobs(session, team_id=team_id, since=since)]

    while not await request.is_disconnected():
        now = utcnow()
        for job in await run_in_threadpool(look, since):
            mark = _fingerprint(job)
            if sent.get(job.id) != mark:
                sent[job.id] = mark
                last_write = time.monotonic()
                yield sse("job", json.dumps(job.model_dump(mode="json")), ident=job.id)
        since = now
        if time.monotonic() - last_write >= keepalive:
            last_write = time.monotonic()
            yield ": keepalive\n\n"
        if time.monotonic() - started >= max_s:
            return
        await asyncio.sleep(interval)


@router.get("/v1/jobs/events", response_class=StreamingResponse,
            responses={200: {"description": "a text/event-stream of `job` events, each with "
                                            "a job's public JSON", "content": {
                                                "text/event-stream": {}}}})
async def stream_job_events(request: Request, key: CurrentKey, session: SessionDep,
                            settings: SettingsDep,
                            interval: Annotated[float, Query(ge=0.2, le=30)] = 1.0,
                            max_s: Annotated[float | None, Query(gt=0, le=86400)] = None,
                            ) -> StreamingResponse:
    """Stream the team's job changes (state, stage, progress, error) as server-sent events.

    Each ``job`` event carries the job as ``GET /v1/jobs/{id}`` returns it. ``max_s`` ends the
    stream after that many seconds (clients reconnect; EventSource does by itself).
    """
    # the key was checked; give the connection back before the long answer starts
    await run_in_threadpool(session.close)
    return StreamingResponse(
        job_events(request, team_id=key.team_id, interval=interval, keepalive=15.0,
                   max_s=min(max_s or settings.events_max_s, settings.events_max_s)),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
