"""Webhooks and their deliveries: the outbox of job ends, its signing and its retries.

A delivery row is made for every (hook, job end) by :func:`sweep`, from the jobs table itself
(each hook keeps a watermark, ``swept_at``), so a job that ends while no API runs still gets
its delivery when one starts again; the unique (hook, job, finished_at) makes that exactly one.
:func:`claim_due` leases due rows with a conditional UPDATE (several API processes never post
the same try twice), and :func:`record_result` marks them delivered, due again after a
back-off, or failed after the last try. Nothing here does network I/O; dispatcher.py posts.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Select, func, select, update
from sqlalchemy.orm import Session

from pirqa.db import JOB_FINISHED, Job, Webhook, WebhookDelivery, new_id, utcnow
from services.api.errors import Invalid
from services.api.jobs.schemas import JobPublic
from services.api.webhooks.schemas import WebhookCreate
from services.api.webhooks.targets import AllowList, Resolver, TargetRefused, check

# a job's finished_at comes from a worker's clock and commits a moment after: look back this
# far behind the watermark (the unique constraint drops what was already made)
SWEEP_SLACK = timedelta(seconds=60)
MAX_BACKOFF_S = 3600.0
SIGNATURE_HEADER = "X-Pirqa-Signature"


def get(session: Session, *, team_id: str, webhook_id: str) -> Webhook | None:
    hook = session.get(Webhook, webhook_id)
    return hook if hook is not None and hook.team_id == team_id else None


def webhooks_query(*, team_id: str) -> Select:
    """The team's webhooks, oldest first."""
    return (select(Webhook).where(Webhook.team_id == team_id)
            .order_by(Webhook.created_at, Webhook.id))


def create(session: Session, *, team_id: str, body: WebhookCreate, allow: AllowList,
           resolve: Resolver) -> Webhook:
    """Register a URL; jobs that end from now on are posted to it. A URL whose host is on a
    private network (and not on the operator's allow-list) is a 422."""
    try:
        check(body.url, allow, resolve=resolve)
    except TargetRefused as exc:
        raise Invalid(f"url: {exc}", code="webhook_target_refused") from None
    now = utcnow()
    hook = Webhook(team_id=team_id, url=body.url, description=body.description,
                   secret=body.secret or "whsec_" + secrets.token_urlsafe(32),
                   created_at=now, swept_at=now)
    session.add(hook)
    session.commit()
    return hook


def delete(session: Session, *, hook: Webhook) -> None:
    """Delete a hook with its deliveries (pending ones are not sent)."""
    session.delete(hook)
    session.commit()


def deliveries_query(*, hook: Webhook) -> Select:
    """A hook's deliveries, newest first."""
    return (select(WebhookDelivery).where(WebhookDelivery.webhook_id == hook.id)
            .order_by(WebhookDelivery.created_at.desc(), WebhookDelivery.id))


# ------------------------------------------------------------------------------ signing


def sign(secret: str, timestamp: int, body: bytes) -> str:
    """The signature header's value: ``t=<unix time>,v1=<hex HMAC-SHA256 of "t." + body>``."""
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256)
    return f"t={timestamp},v1={mac.hexdigest()}"


def verify(secret: str, header: str, body: bytes, *, now: int,
           tolerance_s: int = 300) -> bool:
    """What a receiver does: check the signature and that it is recent (no replays)."""
    fields = dict(part.split("=", 1) for part in header.split(",") if "=" in part)
    try:
        timestamp = int(fields.get("t", ""))
    except ValueError:
        return False
    if abs(now - timestamp) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, timestamp, body), f"t={timestamp},v1="
                               + fields.get("v1", ""))


# ------------------------------------------------------------------------------ outbox


def payload(delivery_id: str, job: Job) -> dict[str, Any]:
    """The JSON body of a delivery: its id, the event and the job as the API shows it."""
    return {"id": delivery_id, "event": f"job.{job.state}",
            "job": JobPublic.model_validate(job).model_dump(mode="json")}


def sweep(session: Session, *, now: datetime | None = None) -> int:
    """Make the deliveries of every job end since each active hook's watermark; return how
    many were made. Safe to run in several processes at once."""
    now = now or utcnow()
    made = 0
    for hook in session.scalars(select(Webhook).where(Webhook.active.is_(True))):
        since = max(hook.created_at, hook.swept_at - SWEEP_SLACK)
        ended = session.scalars(select(Job).where(
            Job.team_id == hook.team_id, Job.state.in_(JOB_FINISHED),
            Job.finished_at.is_not(None), Job.finished_at >= since))
        for job in ended:
            made += _add_once(session, hook=hook, job=job, now=now)
        session.execute(update(Webhook).where(Webhook.id == hook.id,
                                              Webhook.swept_at < now).values(swept_at=now))
    session.commit()
    return made


def _add_once(session: Session, *, hook: Webhook, job: Job, now: datetime) -> int:
    exists = session.scalar(select(func.count()).select_from(WebhookDelivery).where(
        WebhookDelivery.webhook_id == hook.id, WebhookDelivery.job_id == job.id,
        WebhookDelivery.job_finished_at == job.finished_at))
    if exists:
        return 0
    delivery_id = new_id()
    values = {"id": delivery_id, "team_id": hook.team_id, "webhook_id": hook.id,
              "job_id": job.id, "job_finished_at": job.finished_at,
              "event": f"job.{job.state}", "payload": payload(delivery_id, job),
              "state": "pending", "attempts": 0, "next_attempt_at": now, "created_at": now}
    insert = _insert_ignoring_duplicates(session)
    return session.execute(insert.values(**values)).rowcount or 0


def _insert_ignoring_duplicates(session: Session) -> Any:
    """INSERT ... ON CONFLICT DO NOTHING (a concurrent sweep may have made the row)."""
    table = WebhookDelivery.__table__
    if session.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert(table).on_conflict_do_nothing()


@dataclass(frozen=True)
class DueDelivery:
    """A leased try: what the dispatcher needs to post it (plain values, no session)."""

    id: str
    url: str
    secret: str
    event: str
    payload: dict[str, Any]
    attempt: int


def claim_due(session: Session, *, lease_s: float, limit: int = 20,
              now: datetime | None = None) -> list[DueDelivery]:
    """Lease up to ``limit`` due deliveries for one try each (a try that never reports back,
    such as one cut by a restart, is due again when its lease ends)."""
    now = now or utcnow()
    rows = session.execute(
        select(WebhookDelivery.id, WebhookDelivery.attempts, WebhookDelivery.next_attempt_at,
               WebhookDelivery.event, WebhookDelivery.payload, Webhook.url, Webhook.secret)
        .join(Webhook, Webhook.id == WebhookDelivery.webhook_id)
        .where(WebhookDelivery.state == "pending", WebhookDelivery.next_attempt_at <= now,
               Webhook.active.is_(True))
        .order_by(WebhookDelivery.next_attempt_at).limit(limit)).all()
    claimed = []
    for row in rows:
        won = session.execute(update(WebhookDelivery).where(
            WebhookDelivery.id == row.id, WebhookDelivery.state == "pending",
            WebhookDelivery.attempts == row.attempts,
            WebhookDelivery.next_attempt_at == row.next_attempt_at,
        ).values(attempts=row.attempts + 1,
                 next_attempt_at=now + timedelta(seconds=lease_s))).rowcount
        if won:
            claimed.append(DueDelivery(id=row.id, url=row.url, secret=row.secret,
                                       event=row.event, payload=row.payload,
                                       attempt=row.attempts + 1))
    session.commit()
    return claimed


def backoff_s(attempt: int, *, base_s: float) -> float:
    """Seconds to wait after try ``attempt`` (from 1) failed: base, 2 base, 4 base, ..."""
    return min(base_s * 2 ** (attempt - 1), MAX_BACKOFF_S)


def record_result(session: Session, *, delivery_id: str, attempt: int, status: int | None,
                  error: str | None, max_attempts: int, base_backoff_s: float,
                  now: datetime | None = None) -> str:
    """Record try ``attempt``'s outcome; return the delivery's state afterwards."""
    now = now or utcnow()
    ok = status is not None and 200 <= status < 300
    if ok:
        values: dict[str, Any] = {"state": "delivered", "delivered_at": now,
                                  "last_error": None}
    elif attempt >= max_attempts:
        values = {"state": "failed", "last_error": error}
    else:
        values = {"last_error": error, "next_attempt_at":
                  now + timedelta(seconds=backoff_s(attempt, base_s=base_backoff_s))}
    values["last_status"] = status
    # only the lease holder reports (a late answer after the lease ended changes nothing)
    won = session.execute(update(WebhookDelivery).where(
        WebhookDelivery.id == delivery_id, WebhookDelivery.state == "pending",
        WebhookDelivery.attempts == attempt).values(**values)).rowcount
    session.commit()
    if not won:
        return session.scalar(select(WebhookDelivery.state)
                              .where(WebhookDelivery.id == delivery_id)) or "deleted"
    return values.get("state", "pending")
