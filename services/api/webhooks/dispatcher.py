"""The API process's webhook sender: every ``webhook_interval_s`` it turns new job ends into
deliveries (service.sweep), leases the due ones and posts them, signed, at once.

It runs as a task of the API's lifespan, so it lives and dies with the process; every state
it needs is in the database, so a restart only delays the next try. Several API processes
may run it side by side: the leases keep each try to one of them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

import httpx
from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool

import pirqa
from pirqa.config import Settings
from services.api.webhooks import service
from services.api.webhooks.service import SIGNATURE_HEADER, DueDelivery
from services.api.webhooks.targets import AllowList, Resolver, TargetRefused, check, system_resolver

log = logging.getLogger("pirqa.api.webhooks")


def _error_of(response: httpx.Response) -> str | None:
    if response.is_success:
        return None
    text = response.text[:200].strip()
    return f"the receiver answered {response.status_code}" + (f": {text}" if text else "")


async def post(client: httpx.AsyncClient, due: DueDelivery, *, allow: AllowList,
               resolve: Resolver = system_resolver) -> tuple[int | None, str | None]:
    """POST one delivery; return (HTTP status or None, error or None).

    The host is resolved and checked again now (the DNS answer may have changed since the
    registration) and the request goes to the checked address, the Host header and the TLS
    server name staying the URL's host."""
    try:
        target = await run_in_threadpool(check, due.url, allow, resolve=resolve)
    except TargetRefused as exc:
        return None, f"not sent: {exc}"[:500]
    body = json.dumps(due.payload, separators=(",", ":"), sort_keys=True).encode()
    headers = {"Content-Type": "application/json", "User-Agent": f"pirqa/{pirqa.__version__}",
               "X-Pirqa-Event": due.event, "X-Pirqa-Delivery": due.id,
               "X-Pirqa-Attempt": str(due.attempt), "Host": target.host_header,
               SIGNATURE_HEADER: service.sign(due.secret, int(time.time()), body)}
    extensions = {"sni_hostname": target.sni_hostname} if target.sni_hostname else None
    try:
        response = await client.post(target.url, content=body, headers=headers,
                                     extensions=extensions)
    except httpx.HTTPError as exc:
        return None, f"could not reach the receiver: {type(exc).__name__}: {exc}"[:500]
    return response.status_code, _error_of(response)


async def dispatch_once(app: FastAPI, client: httpx.AsyncClient) -> int:
    """One round: sweep, lease, post, record. Return how many tries were made."""
    settings: Settings = app.state.settings
    sessionmaker = app.state.sessionmaker
    lease_s = 2 * settings.webhook_timeout_s + 5

    def claim() -> list[DueDelivery]:
        with sessionmaker() as session:
            service.sweep(session)
            return service.claim_due(session, lease_s=lease_s)

    due = await run_in_threadpool(claim)
    results = await asyncio.gather(*(post(client, d, allow=app.state.webhook_allow,
                                          resolve=app.state.resolve_host) for d in due))

    def record() -> None:
        with sessionmaker() as session:
            for d, (status, error) in zip(due, results, strict=True):
                state = service.record_result(
                    session, delivery_id=d.id, attempt=d.attempt, status=status, error=error,
                    max_attempts=settings.webhook_max_attempts,
                    base_backoff_s=settings.webhook_backoff_s)
                if state == "failed":
                    log.warning("webhook delivery %s failed after %d tries: %s", d.id,
                                d.attempt, error)

    if due:
        await run_in_threadpool(record)
    return len(due)


async def run(app: FastAPI) -> None:
    """Dispatch until cancelled. A round that fails (database down) is logged and the next
    one tries again: the outbox keeps everything."""
    settings: Settings = app.state.settings
    timeout = httpx.Timeout(settings.webhook_timeout_s)
    async with httpx.AsyncClient(timeout=timeout, follow_redirects=False) as client:
        while True:
            try:
                await dispatch_once(app, client)
            except Exception:  # noqa: BLE001 - a scheduled loop logs and goes on
                log.exception("webhook dispatch round failed; trying again")
            await asyncio.sleep(settings.webhook_interval_s)


@contextlib.asynccontextmanager
async def running(app: FastAPI) -> AsyncIterator[Any]:
    """Run the dispatcher beside the app while the lifespan lasts."""
    task = asyncio.create_task(run(app), name="pirqa-webhooks")
    try:
        yield task
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
