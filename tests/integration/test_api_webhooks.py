"""Webhooks and the job event stream against ``pirqa serve`` on a real PostgreSQL database.

A real HTTP receiver on 127.0.0.1 (a thread running http.server) records every POST and
answers what the test tells it to. Jobs end through the library's state machine (as a worker
ends them), so these tests need no Celery workers. The API is a subprocess, so that it can be
killed (SIGKILL, no clean shutdown) in the middle of the retries and started again.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest
from fixtures_services import Proc, create_database, drop_database, start_api, wait_for

from pirqa import jobs
from pirqa.client import PirqaClient
from pirqa.db import init_db, make_engine, make_sessionmaker
from services.api.webhooks.service import SIGNATURE_HEADER, verify

pytestmark = pytest.mark.integration

FAST_WEBHOOKS_ENV = {"PIRQA_WEBHOOK_INTERVAL_S": "0.2", "PIRQA_WEBHOOK_BACKOFF_S": "0.3",
                     "PIRQA_WEBHOOK_TIMEOUT_S": "2", "PIRQA_WEBHOOK_MAX_ATTEMPTS": "6",
                     "PIRQA_WEBHOOK_ALLOW_HOSTS": "127.0.0.1"}  # the receiver, allowed


@dataclass
class Hit:
    path: str
    headers: dict[str, str]
    body: bytes
    status: int

    @property
    def json(self) -> dict:
        return json.loads(self.body)


@dataclass
class Receiver:
    """A local HTTP server: ``answer(path, n)`` gives the status of the n-th try (from 1) of
    the delivery being posted (by its X-Pirqa-Delivery id) to ``path``; every POST is kept
    in ``hits``."""

    url: str
    hits: list[Hit] = field(default_factory=list)
    answer: Callable[[str, int], int] = lambda path, n: 200
    lock: threading.Lock = field(default_factory=threading.Lock)

    def to(self, path: str) -> list[Hit]:
        with self.lock:
            return [h for h in self.hits if h.path == path]


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    rec: Receiver

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 - http.server's name
            body = self.rfile.read(int(self.headers.get("content-length", 0)))
            with rec.lock:
                delivery = self.headers.get("X-Pirqa-Delivery")
                n = 1 + sum(1 for h in rec.hits if h.headers.get("X-Pirqa-Delivery") == delivery)
                status = rec.answer(self.path, n)
                rec.hits.append(Hit(self.path, dict(self.headers), body, status))
            self.send_response(status)
            self.send_header("Content-Length", "2")
            self.end_headers()
            self.wfile.write(b"ok")

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    rec = Receiver(url=f"http://127.0.0.1:{server.server_address[1]}")
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield rec
    server.shutdown()
    server.server_close()


@dataclass
class Api:
    env: dict[str, str]
    log: Path
    proc: Proc | None = None
    url: str = ""

    def start(self) -> Api:
        self.proc, self.url = start_api(self.env, self.log)
        return self

    def client(self, key: str) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {key}"},
                            timeout=30)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Api, str]]:
    """``pirqa serve`` on a fresh database with fast webhook retries; (api, db url)."""
    import os

    root = tmp_path_factory.mktemp("hooks")
    url = create_database("pirqa_hooks")
    init_db(url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update(FAST_WEBHOOKS_ENV, PIRQA_DATA_DIR=str(root / "var"), PIRQA_DATABASE_URL=url,
               PIRQA_SECRET_KEY="hooks-" + uuid.uuid4().hex, PYTHONUNBUFFERED="1")
    api = Api(env=env, log=root / "api.log").start()
    try:
        yield api, url
    finally:
        if api.proc is not None:
            api.proc.stop()
        drop_database(url)


@pytest.fixture
def api(server, make_team) -> tuple[Api, str, str, str]:
    """The module's API and a new team of its own: (api, db url, member key, team id)."""
    api, url = server
    if not api.proc or not api.proc.alive():
        api.start()
    team = make_team(roles=("member",), url=url)
    return api, url, team.keys["member"], team.id


def end_job(db_url: str, team_id: str, *, state: str = "succeeded") -> str:
    """Make a job of the team and end it through pirqa.jobs, as a worker does."""
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            job = jobs.create_job(s, team_id=team_id, kind="train", params={})
            jobs.start_attempt(s, job.id, task_id=None)
            if state == "succeeded":
                jobs.succeed(s, job.id)
            else:
                jobs.fail(s, job.id, error="the cloud holds no points inside the footprint")
            return job.id
    finally:
        engine.dispose()


def deliveries(api: Api, key: str, hook_id: str) -> list[dict]:
    with PirqaClient(api.url, key) as c:  # every page, following the next links
        return list(c.pages(f"/v1/webhooks/{hook_id}/deliveries", limit=2))


def test_one_signed_delivery_per_job_across_an_api_restart(api, receiver: Receiver) -> None:
    server, db_url, key, team_id = api
    # the receiver fails the first three tries of every delivery, then takes it
    receiver.answer = lambda path, n: 200 if n > 3 else 500
    with server.client(key) as c:
        r = c.post("/v1/webhooks", json={"url": receiver.url + "/hook"})
        assert r.status_code == 201, r.text
        hook = r.json()
        assert hook["secret"].startswith("whsec_")
        assert "secret" not in c.get(f"/v1/webhooks/{hook['id']}").json()
    job_a = end_job(db_url, team_id)
    job_b = end_job(db_url, team_id, state="failed")
    wait_for(lambda: {job_a, job_b} <= {h.json["job"]["id"] for h in receiver.hits},
             timeout=30, what="the first tries of both deliveries")
    server.proc.kill9()  # in the middle of the retries: nothing recorded after this point
    job_c = end_job(db_url, team_id)  # ends while no API runs
    server.start()
    wait_for(lambda: all(any(h.status == 200 and h.json["job"]["id"] == j for h in receiver.hits)
                         for j in (job_a, job_b, job_c)), timeout=60,
             what="every delivery to succeed after the restart")
    time.sleep(1.0)  # nothing more may arrive
    with receiver.lock:
        hits = list(receiver.hits)
    for job_id, event in ((job_a, "job.succeeded"), (job_b, "job.failed"),
                          (job_c, "job.succeeded")):
        mine = [h for h in hits if h.json["job"]["id"] == job_id]
        assert [h.status for h in mine].count(200) == 1, [h.status for h in mine]
        assert len(mine) == 4  # three refused tries, then the one taken
        assert len({h.headers["X-Pirqa-Delivery"] for h in mine}) == 1  # one delivery
        for h in mine:
            assert verify(hook["secret"], h.headers[SIGNATURE_HEADER], h.body,
                          now=int(time.time()))
            assert not verify("whsec_not-the-secret", h.headers[SIGNATURE_HEADER], h.body,
                              now=int(time.time()))
            assert h.json["event"] == event == h.headers["X-Pirqa-Event"]
        assert [int(h.headers["X-Pirqa-Attempt"]) for h in mine] == [1, 2, 3, 4]
    failed_body = next(h for h in hits if h.json["job"]["id"] == job_b).json
    assert failed_body["job"]["error"] == "the cloud holds no points inside the footprint"
    listed = {d["job_id"]: d for d in deliveries(server, key, hook["id"])}
    assert set(listed) == {job_a, job_b, job_c}
    assert all(d["state"] == "delivered" and d["attempts"] == 4 and d["last_status"] == 200
               for d in listed.values()), listed


def test_a_wrong_secret_and_a_500_are_retried_then_recorded_failed(api, receiver) -> None:
    server, db_url, key, team_id = api
    statuses = {"/bad-secret": 401, "/broken": 500}
    receiver.answer = lambda path, n: statuses[path]
    with server.client(key) as c:
        bad = c.post("/v1/webhooks", json={"url": receiver.url + "/bad-secret"}).json()
        broken = c.post("/v1/webhooks", json={"url": receiver.url + "/broken"}).json()
    job = end_job(db_url, team_id)
    wait_for(lambda: all(d["state"] == "failed" for h in (bad, broken)
                         for d in deliveries(server, key, h["id"]) or [{"state": "none"}]),
             timeout=60, what="both deliveries to be given up")
    for hook, status in ((bad, 401), (broken, 500)):
        (d,) = deliveries(server, key, hook["id"])
        assert d["job_id"] == job and d["attempts"] == 6 and d["last_status"] == status
        assert f"answered {status}" in d["last_error"]
        assert d["payload"]["job"]["id"] == job  # the body is kept: nothing lost
    # a receiver with a wrong secret refuses the signature (that is why it answered 401)
    hit = receiver.to("/bad-secret")[0]
    assert not verify("whsec_" + "x" * 43, hit.headers[SIGNATURE_HEADER], hit.body,
                      now=int(time.time()))
    assert verify(bad["secret"], hit.headers[SIGNATURE_HEADER], hit.body, now=int(time.time()))
    assert len(receiver.to("/bad-secret")) == len(receiver.to("/broken")) == 6


def test_webhook_urls_are_checked(api) -> None:
    server, _db, key, _team = api
    with server.client(key) as c:
        for url in ("ftp://example.org/x", "not a url", "http://user:pw@example.org/hook"):
            r = c.post("/v1/webhooks", json={"url": url})
            assert r.status_code == 422, r.text
            assert "url" in r.json()["error"]["message"]
        r = c.get(f"/v1/webhooks/{uuid.uuid4()}/deliveries")
        assert r.status_code == 404


def test_the_event_stream_sends_job_changes(api) -> None:
    server, db_url, key, team_id = api
    engine = make_engine(db_url)
    sessions = make_sessionmaker(engine)
    with sessions() as s:
        job = jobs.create_job(s, team_id=team_id, kind="train", params={})
    seen: list[dict] = []
    done = threading.Event()

    def listen() -> None:
        with server.client(key) as c, c.stream("GET", "/v1/jobs/events",
                                               params={"interval": 0.2, "max_s": 20}) as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/event-stream")
            event = None
            for line in r.iter_lines():
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:") and event == "job":
                    data = json.loads(line[5:])
                    if data["id"] == job.id:
                        seen.append(data)
                    if data["state"] == "succeeded":
                        done.set()
                        return

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    wait_for(lambda: seen, timeout=15, what="the queued job's event")
    with sessions() as s:
        jobs.start_attempt(s, job.id, task_id=None)
        jobs.set_progress(s, job.id, stage="inpaint", progress=0.5)
    wait_for(lambda: any(e["progress"] == 0.5 for e in seen), timeout=15,
             what="the progress event")
    with sessions() as s:
        jobs.succeed(s, job.id)
    assert done.wait(15), seen
    engine.dispose()
    states = [(e["state"], e["stage"], e["progress"]) for e in seen]
    assert states[0][0] == "queued"
    assert ("running", "inpaint", 0.5) in states
    assert states[-1][0] == "succeeded" and states[-1][2] == 1.0
    assert len(states) == len(set(states))  # each change once
    # no key, no stream
    with httpx.Client(base_url=server.url, timeout=10) as anon:
        r = anon.get("/v1/jobs/events")
        assert r.status_code == 401
