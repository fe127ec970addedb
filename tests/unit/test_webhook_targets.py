"""Webhooks may not be pointed at private networks (server-side request forgery): the check
of an address, the operator's allow-list, the registration's 422, and a delivery that
resolves the host again and connects to the address it checked (DNS rebinding), against a
real HTTP receiver on 127.0.0.1 and the embedded API (SQLite, no servers).

DNS is the one part a test cannot own here: the API's resolver (``app.state.resolve_host``)
is replaced by a table of answers that change, as a rebinding attacker's name server's do.
"""

from __future__ import annotations

import asyncio

import httpx
import pytest
from receivers import start_receiver

from pirqa.config import Settings
from pirqa.db import WebhookDelivery, make_sessionmaker
from pirqa.errors import PirqaInputError
from services.api.webhooks.dispatcher import dispatch_once
from services.api.webhooks.targets import AllowList, TargetRefused, check

NONE = AllowList.parse([])


def answers(table: dict[str, list[str]]):
    def resolve(host: str, port: int) -> list[str]:
        if host not in table:
            raise OSError(f"[Errno -2] Name or service not known: {host}")
        return table[host]
    return resolve


@pytest.mark.parametrize(("url", "kind"), [
    ("http://127.0.0.1:8000/hook", "loopback"),
    ("http://localhost/hook", "loopback"),
    ("http://10.1.2.3/hook", "private"),
    ("http://192.168.0.10/hook", "private"),
    ("http://169.254.169.254/latest/meta-data/", "link-local"),  # the cloud metadata service
    ("http://[::1]:9/hook", "loopback"),
    ("http://[::ffff:127.0.0.1]/hook", "loopback"),  # IPv4-mapped IPv6
    ("http://[fe80::1]/hook", "link-local"),
    ("http://[fd00::5]/hook", "private"),
    ("http://0.0.0.0:8000/hook", "unspecified"),
    ("http://100.64.0.7/hook", "not globally routable"),  # carrier-grade NAT
    ("http://224.0.0.1/hook", "multicast"),
])
def test_non_public_targets_are_refused(url: str, kind: str) -> None:
    resolve = answers({"localhost": ["127.0.0.1", "::1"]})
    with pytest.raises(TargetRefused, match=f" {kind} address"):
        check(url, NONE, resolve=resolve)


def test_a_public_target_is_pinned_to_the_address_that_was_checked() -> None:
    resolve = answers({"hooks.example.org": ["93.184.216.34", "2606:2800:220:1::1"]})
    t = check("https://hooks.example.org:8443/pirqa?team=7", NONE, resolve=resolve)
    assert t.url == "https://93.184.216.34:8443/pirqa?team=7"
    assert t.host_header == "hooks.example.org:8443" and t.sni_hostname == "hooks.example.org"
    t = check("http://[2606:2800:220:1::1]/h", NONE, resolve=resolve)
    assert t.url == "http://[2606:2800:220:1::1]/h" and t.host_header == "[2606:2800:220:1::1]"
    assert t.sni_hostname is None


def test_one_private_answer_among_public_ones_is_enough_to_refuse() -> None:
    resolve = answers({"mixed.example.org": ["93.184.216.34", "10.0.0.5"]})
    with pytest.raises(TargetRefused, match="'mixed.example.org' resolves to 10.0.0.5"):
        check("http://mixed.example.org/", NONE, resolve=resolve)


def test_a_name_that_does_not_resolve_is_refused() -> None:
    with pytest.raises(TargetRefused, match="does not resolve"):
        check("http://nowhere.invalid/", NONE, resolve=answers({}))


def test_the_allow_list_names_hosts_addresses_and_networks() -> None:
    allow = AllowList.parse(["Receiver.LAN", "127.0.0.1", "10.20.0.0/16", "[fd00::/8]"])
    resolve = answers({"receiver.lan": ["192.168.7.7"], "other.lan": ["192.168.7.8"]})
    assert check("http://receiver.lan:9/", allow, resolve=resolve).url == "http://192.168.7.7:9/"
    assert check("http://127.0.0.1:9/", allow, resolve=resolve)
    assert check("http://10.20.3.4/", allow, resolve=resolve)
    assert check("http://[fd00::5]/", allow, resolve=resolve)
    for url in ("http://other.lan/", "http://10.21.0.1/", "http://127.0.0.2/",
                "http://169.254.169.254/"):
        with pytest.raises(TargetRefused):
            check(url, allow, resolve=resolve)
    with pytest.raises(ValueError, match="CIDR"):
        AllowList.parse(["10.0.0.0/99"])
    with pytest.raises(PirqaInputError, match="CIDR"):
        Settings.from_env({"PIRQA_WEBHOOK_ALLOW_HOSTS": "hooks.lan,10.0.0.0/33"})
    assert Settings.from_env({"PIRQA_WEBHOOK_ALLOW_HOSTS": "hooks.lan, 10.0.0.0/8"}
                             ).webhook_allow_hosts == ("hooks.lan", "10.0.0.0/8")


# ------------------------------------------------------------------ the API and a delivery


@pytest.fixture
def receiver():
    """A real HTTP receiver on 127.0.0.1: its port and the POSTs it got."""
    base, got, stop = start_receiver()
    yield int(base.rsplit(":", 1)[1]), got
    stop()


@pytest.fixture
def api(tmp_path):
    from conftest import embedded_api

    yield from embedded_api(tmp_path, webhook_interval_s=3600.0,
                            webhook_allow_hosts=("receiver.test",))


def _end_a_job(app, team_id: str) -> str:
    from conftest import finished_job

    return finished_job(app, team_id)


def _dispatch(app) -> None:
    async def once() -> None:
        async with httpx.AsyncClient(timeout=5, follow_redirects=False) as client:
            await dispatch_once(app, client)
    asyncio.run(once())


def test_registration_refuses_private_targets_with_a_422(api) -> None:
    app, client, auth, _team = api
    app.state.resolve_host = answers({"intranet.example.org": ["10.0.0.8"]})
    for url, says in (("http://127.0.0.1:9/hook", "127.0.0.1 is a loopback address"),
                      ("http://169.254.169.254/latest/meta-data/", "a link-local address"),
                      ("http://intranet.example.org/hook", "resolves to 10.0.0.8"),
                      ("http://nowhere.example.org/hook", "does not resolve")):
        r = client.post("/v1/webhooks", headers=auth, json={"url": url})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "webhook_target_refused"
        assert says in r.json()["error"]["message"], r.json()
    assert client.get("/v1/webhooks", headers=auth).json()["items"] == []


def test_a_name_rebound_to_loopback_after_registration_is_not_posted_to(api, receiver) -> None:
    app, client, auth, team_id = api
    port, got = receiver
    dns = {"hooks.example.org": ["93.184.216.34"]}  # public when the hook is registered
    app.state.resolve_host = answers(dns)
    r = client.post("/v1/webhooks", headers=auth,
                    json={"url": f"http://hooks.example.org:{port}/hook"})
    assert r.status_code == 201, r.text
    dns["hooks.example.org"] = ["127.0.0.1"]  # ... and the attacker's name server rebinds it
    _end_a_job(app, team_id)
    _dispatch(app)
    assert got == []  # nothing reached the loopback receiver
    (d,) = client.get(f"/v1/webhooks/{r.json()['id']}/deliveries",
                      headers=auth).json()["items"]
    assert d["state"] == "pending" and d["attempts"] == 1 and d["last_status"] is None
    assert d["last_error"].startswith("not sent: webhooks may not post to private networks: "
                                      "'hooks.example.org' resolves to 127.0.0.1")


def test_an_allowed_name_is_posted_to_the_address_it_resolved_to(api, receiver) -> None:
    """receiver.test exists in no DNS: the delivery reaches 127.0.0.1 only because it
    connects to the checked address, with the URL's host in the Host header."""
    app, client, auth, team_id = api
    port, got = receiver
    app.state.resolve_host = answers({"receiver.test": ["127.0.0.1"]})
    r = client.post("/v1/webhooks", headers=auth,
                    json={"url": f"http://receiver.test:{port}/pirqa"})
    assert r.status_code == 201, r.text
    job_id = _end_a_job(app, team_id)
    _dispatch(app)
    assert [(path, headers["Host"]) for path, headers, _ in got] == [
        ("/pirqa", f"receiver.test:{port}")]
    with make_sessionmaker(app.state.engine)() as s:
        (d,) = s.query(WebhookDelivery).all()
        assert (d.job_id, d.state, d.last_status) == (job_id, "delivered", 204)
