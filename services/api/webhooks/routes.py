from __future__ import annotations

from fastapi import APIRouter, Request, Response

from pirqa.db import Webhook
from services.api.audit import service as audit
from services.api.deps import CurrentKey, SessionDep, WriterKey, require_writer
from services.api.errors import COMMON_ERRORS, error_responses, not_found
from services.api.pagination import LINK_HEADER, Page, PagingDep
from services.api.webhooks import service
from services.api.webhooks.schemas import (
    DeliveryPublic,
    WebhookCreate,
    WebhookCreated,
    WebhookPublic,
)

router = APIRouter(tags=["webhooks"], responses=error_responses(*COMMON_ERRORS, 403, 404))


def _get(session, key, webhook_id: str) -> Webhook:
    hook = service.get(session, team_id=key.team_id, webhook_id=webhook_id)
    if hook is None:
        raise not_found("webhook", webhook_id)
    return hook


@router.post("/v1/webhooks", response_model=WebhookCreated, status_code=201,
             responses=error_responses(422))
def create_webhook(body: WebhookCreate, key: WriterKey, session: SessionDep,
                   request: Request) -> WebhookCreated:
    """Register a URL for the team's job ends; the answer shows the signing secret once.

    Each job that ends afterwards (succeeded, failed or cancelled) is POSTed to it as JSON,
    signed in the ``X-Pirqa-Signature`` header: ``t=<unix time>,v1=<hex HMAC-SHA256 of
    "<t>." + body>``; a delivery is tried until the receiver answers 2xx, with back-off.

    The URL's host must resolve to public addresses only (checked again at each delivery):
    a private, loopback or link-local target is a 422 ``webhook_target_refused`` unless the
    operator's ``PIRQA_WEBHOOK_ALLOW_HOSTS`` names it.
    """
    state = request.app.state
    hook = service.create(session, team_id=key.team_id, body=body, allow=state.webhook_allow,
                          resolve=state.resolve_host)
    audit.record(session, key=key, action="webhook.create", target_type="webhook",
                 target_id=hook.id, details={"url": hook.url})
    return WebhookCreated(**WebhookPublic.model_validate(hook).model_dump(), secret=hook.secret)


@router.get("/v1/webhooks", response_model=Page[WebhookPublic], responses=LINK_HEADER)
def list_webhooks(key: CurrentKey, session: SessionDep, paging: PagingDep) -> dict:
    """List the team's webhooks, oldest first."""
    return paging.rows(session, service.webhooks_query(team_id=key.team_id))


@router.get("/v1/webhooks/{webhook_id}", response_model=WebhookPublic)
def read_webhook(webhook_id: str, key: CurrentKey, session: SessionDep) -> Webhook:
    """Return one webhook (without its secret)."""
    return _get(session, key, webhook_id)


@router.delete("/v1/webhooks/{webhook_id}", status_code=204)
def delete_webhook(webhook_id: str, key: CurrentKey, session: SessionDep) -> Response:
    """Delete a webhook and its deliveries; pending ones are not sent."""
    hook = _get(session, key, webhook_id)
    require_writer(key)
    url = hook.url
    service.delete(session, hook=hook)
    audit.record(session, key=key, action="webhook.delete", target_type="webhook",
                 target_id=webhook_id, details={"url": url})
    return Response(status_code=204)


@router.get("/v1/webhooks/{webhook_id}/deliveries", response_model=Page[DeliveryPublic],
            responses=LINK_HEADER)
def list_deliveries(webhook_id: str, key: CurrentKey, session: SessionDep,
                    paging: PagingDep) -> dict:
    """List a webhook's deliveries, newest first: state, tries, the receiver's last answer."""
    hook = _get(session, key, webhook_id)
    return paging.rows(session, service.deliveries_query(hook=hook),
                       DeliveryPublic.model_validate)
