"""The web app's serving (deep links, CSP, gzipped assets, offline docs) and the webhook
outbox's bookkeeping, on the embedded default (SQLite, local store, no servers)."""

from __future__ import annotations

import gzip
import hashlib
import hmac
from datetime import timedelta

import pytest

from pirqa.db import WebhookDelivery, make_sessionmaker, utcnow
from services.api.web.routes import STATIC
from services.api.webhooks import service as hooks


@pytest.fixture
def embedded(tmp_path):
    from conftest import embedded_api

    for app, client, auth, _team in embedded_api(tmp_path, webhook_interval_s=3600.0,
                                                 webhook_allow_hosts=("127.0.0.1",)):
        yield app, client, auth


# ------------------------------------------------------------------------------ the app


def test_deep_links_load_the_app_under_a_strict_csp(embedded) -> None:
    _app, client, _auth = embedded
    for path in ("/", "/sites", "/jobs/0b5c-not-even-a-real-id", "/webhooks"):
        r = client.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-type"].startswith("text/html")
        assert '<script type="module" src="/app/app.js">' in r.text
        csp = r.headers["content-security-policy"]
        script = next(d for d in csp.split(";") if d.strip().startswith("script-src"))
        # no inline script, no CDN, no eval; WebAssembly compiled (the viewer's laz-perf)
        assert script.split()[1:] == ["'self'", "'wasm-unsafe-eval'"]
        assert "frame-ancestors 'none'" in csp
    # an unknown path outside the app stays a JSON 404
    r = client.get("/no/such/page")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_assets_come_gzipped_or_plain_and_nothing_outside_the_folder(embedded) -> None:
    _app, client, _auth = embedded
    zipped = client.get("/app/app.js", headers={"Accept-Encoding": "gzip"})
    assert zipped.status_code == 200
    assert zipped.headers["content-encoding"] == "gzip"
    assert zipped.headers["content-type"].startswith("text/javascript")
    plain = client.get("/app/app.js", headers={"Accept-Encoding": "identity"})
    assert "content-encoding" not in plain.headers
    assert plain.content == gzip.decompress((STATIC / "app.js.gz").read_bytes())
    assert len(plain.content) > 100_000  # three.js is in the bundle
    assert client.get("/app/hash-worker.js").status_code == 200
    for bad in ("/app/../routes.py", "/app/%2e%2e/routes.py", "/app/nothing.js"):
        assert client.get(bad).status_code == 404, bad


def test_the_built_app_loads_nothing_from_elsewhere() -> None:
    js = gzip.decompress((STATIC / "app.js.gz").read_bytes()).decode()
    pages = [(STATIC / n).read_text() for n in ("index.html", "docs.html", "redoc.html")]
    for text in [js, *pages]:
        for cdn in ("cdn.jsdelivr", "unpkg.com", "cdnjs", "googleapis"):
            assert cdn not in text
    # the key never goes into a URL: the app sends it as a header only
    assert "Bearer" in js and "?key=" not in js and "api_key=" not in js


def test_docs_work_offline_with_an_authorize_button(embedded) -> None:
    _app, client, _auth = embedded
    for path, asset in (("/docs", "/app/vendor/swagger-ui-bundle.js"),
                        ("/redoc", "/app/vendor/redoc.standalone.js")):
        r = client.get(path)
        assert r.status_code == 200 and asset in r.text and "http" not in r.text
        js = client.get(asset)
        assert js.status_code == 200 and len(js.content) > 500_000
    spec = client.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"] == {
        "type": "http", "scheme": "bearer",
        "description": "an API key from 'pirqa admin create-key'"}
    assert spec["paths"]["/v1/jobs"]["post"]["security"] == [{"bearer": []}]
    assert "security" not in spec["paths"]["/healthz"]["get"]


# ------------------------------------------------------------------------------ signing


def test_signature_is_hmac_sha256_of_timestamp_and_body() -> None:
    body = b'{"event":"job.succeeded"}'
    expected = hmac.new(b"whsec_k", b"1700000000." + body, hashlib.sha256).hexdigest()
    assert hooks.sign("whsec_k", 1700000000, body) == f"t=1700000000,v1={expected}"
    header = hooks.sign("whsec_k", 1700000000, body)
    assert hooks.verify("whsec_k", header, body, now=1700000100)
    assert not hooks.verify("whsec_other", header, body, now=1700000100)
    assert not hooks.verify("whsec_k", header, body + b" ", now=1700000100)
    assert not hooks.verify("whsec_k", header, body, now=1700000000 + 301)  # a replay
    assert not hooks.verify("whsec_k", "garbage", body, now=1700000000)


def test_backoff_doubles_up_to_an_hour() -> None:
    assert [hooks.backoff_s(n, base_s=5) for n in (1, 2, 3, 4)] == [5, 10, 20, 40]
    assert hooks.backoff_s(30, base_s=5) == hooks.MAX_BACKOFF_S


# ------------------------------------------------------------------------------ outbox


def _finished_job(app, team_id: str) -> str:
    from conftest import finished_job

    return finished_job(app, team_id)


def test_outbox_makes_one_delivery_per_job_end_and_retries_it(embedded) -> None:
    app, client, auth = embedded
    team_id = client.get("/v1/me", headers=auth).json()["team"]["id"]
    before = _finished_job(app, team_id)  # ended before the hook existed: not posted
    r = client.post("/v1/webhooks", headers=auth, json={"url": "http://127.0.0.1:9/hook",
                                                         "secret": "s" * 20})
    assert r.status_code == 201 and r.json()["secret"] == "s" * 20
    hook_id = r.json()["id"]
    job_id = _finished_job(app, team_id)
    Session = make_sessionmaker(app.state.engine)
    with Session() as s:
        assert hooks.sweep(s) == 1
        assert hooks.sweep(s) == 0  # the same end again: nothing new
        (d,) = s.query(WebhookDelivery).all()
        assert d.job_id == job_id != before and d.event == "job.succeeded"
        assert d.payload["id"] == d.id and d.payload["job"]["state"] == "succeeded"
        now = utcnow()
        (due,) = hooks.claim_due(s, lease_s=30, now=now)
        assert due.attempt == 1 and due.url.endswith("/hook")
        assert hooks.claim_due(s, lease_s=30, now=now) == []  # leased: not twice
        state = hooks.record_result(s, delivery_id=d.id, attempt=1, status=503,
                                    error="the receiver answered 503", max_attempts=2,
                                    base_backoff_s=10, now=now)
        assert state == "pending"
        assert hooks.claim_due(s, lease_s=30, now=now + timedelta(seconds=5)) == []
        (due,) = hooks.claim_due(s, lease_s=30, now=now + timedelta(seconds=11))
        assert due.attempt == 2
        # a late answer of the first try changes nothing
        assert hooks.record_result(s, delivery_id=d.id, attempt=1, status=200, error=None,
                                   max_attempts=2, base_backoff_s=10) == "pending"
        hooks.record_result(s, delivery_id=d.id, attempt=2, status=None,
                            error="could not reach the receiver", max_attempts=2,
                            base_backoff_s=10)
        s.expire_all()
        assert s.get(WebhookDelivery, d.id).state == "failed"
    listed = client.get(f"/v1/webhooks/{hook_id}/deliveries", headers=auth).json()["items"]
    assert [(x["state"], x["attempts"], x["last_error"]) for x in listed] == [
        ("failed", 2, "could not reach the receiver")]
    assert client.delete(f"/v1/webhooks/{hook_id}", headers=auth).status_code == 204
    assert client.get(f"/v1/webhooks/{hook_id}/deliveries", headers=auth).status_code == 404
