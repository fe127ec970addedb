"""An upload commit survives a real ``kill -9`` of the API at each of its steps (issue 15, 5).

``pirqa serve`` runs as a subprocess with ``PIRQA_TEST_STOP_AT=<step>`` (``pirqa.faults``): it
stops itself (SIGSTOP) at that step of the commit, the test sees it stopped and kills it with
-9, so the crash happens exactly there and nothing after it runs. A second ``pirqa serve`` on
the same database and store then takes the client's retry (a part sent again, the commit
sent again): the upload must end committed with the declared bytes, one ``upload.commit``
event, and no multipart upload or part left behind. Both stacks a user runs: the embedded
default (SQLite, the local store) and PostgreSQL with S3 (SeaweedFS).

The second ``pirqa serve`` of a backend is one process for all its steps (the API keeps
nothing of an upload in memory and recovers nothing at start-up: every request reads the
database and the store), each step's upload in a team of its own; the killed one is a new
process per step, started with that step's ``PIRQA_TEST_STOP_AT``.

Before the fix of finding 5 the API killed after ``complete_multipart`` left the row
``created`` and every later commit or part PUT a 500.
"""

from __future__ import annotations

import hashlib
import os
import random
import signal
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from fixtures_services import start_api, stopped, wait_for

from pirqa import faults
from pirqa.commands.admin import create_key, create_team
from pirqa.config import Settings
from pirqa.db import init_db
from pirqa.storage import LocalStore, ObjectNotFoundError, store_from_settings

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
PART = 5 * 1024 * 1024  # S3's smallest part but the last

# what each step leaves behind, when the API dies there: (joined object there, parts there)
LEFT_BEHIND = {
    faults.COMMIT_BEFORE_COMPLETE: (False, True),
    faults.COMPLETE_JOINED: (True, True),  # local: written, parts kept; S3: joined and ended
    faults.COMPLETE_ENDED: (True, False),
    faults.COMMIT_AFTER_COMPLETE: (True, False),
}


def _env(root: Path, request: pytest.FixtureRequest, backend: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIRQA_")}
    env.update({"PIRQA_DATA_DIR": str(root / "var"), "PIRQA_SECRET_KEY": "crash-test",
                "PIRQA_PART_SIZE": str(PART),
                "PYTHONPATH": os.pathsep.join([str(REPO / "shared"), str(REPO)])})
    if backend == "postgres+s3":
        env.update(request.getfixturevalue("seaweed").env())
        env["PIRQA_DATABASE_URL"] = request.getfixturevalue("pg_url")
    return env


@pytest.fixture(scope="module")
def survivors(tmp_path_factory: pytest.TempPathFactory
              ) -> Iterator[Callable[..., tuple[dict[str, str], str]]]:
    """Per backend, started on its first step: its environment and the ``pirqa serve`` that
    takes the retries after each kill."""
    started: dict[str, tuple[dict[str, str], str]] = {}
    procs = []

    def get(backend: str, request: pytest.FixtureRequest) -> tuple[dict[str, str], str]:
        if backend not in started:
            root = tmp_path_factory.mktemp(backend.replace("+", "-"))
            env = _env(root, request, backend)
            init_db(Settings.from_env(env).database_url)
            proc, url = start_api(env, root / "api-survivor.log")
            procs.append(proc)
            started[backend] = (env, url)
        return started[backend]

    try:
        yield get
    finally:
        for proc in procs:
            proc.stop()


def _parts_left(store, key: str, multipart_id: str) -> bool:
    try:
        return bool(store.list_parts(key, multipart_id))
    except ObjectNotFoundError:
        return False


# S3 ends a multipart upload in the call that joins it: it has no COMPLETE_ENDED step
CASES = [("embedded", step) for step in faults.COMMIT_STEPS] + [
    ("postgres+s3", step) for step in faults.COMMIT_STEPS if step != faults.COMPLETE_ENDED]


@pytest.mark.parametrize(("backend", "step"), CASES)
def test_an_api_killed_at_a_commit_step_leaves_an_upload_that_ends_committed(
        tmp_path: Path, request: pytest.FixtureRequest, survivors, backend: str,
        step: str) -> None:
    env, survivor = survivors(backend, request)
    settings = Settings.from_env(env)
    store = store_from_settings(settings)
    _team_id, team = create_team(settings.database_url, f"crash-{uuid.uuid4().hex[:10]}")
    h = {"Authorization": "Bearer " + create_key(settings.database_url, team=team,
                                                 role="member")[1]}
    op = {"Authorization": "Bearer " + create_key(settings.database_url, team=team,
                                                  role="operator")[1]}
    data = random.Random(step).randbytes(PART + 100)

    doomed, url = start_api({**env, faults.STOP_AT_ENV: step}, tmp_path / "api-1.log")
    try:
        with httpx.Client(base_url=url, timeout=60) as c:
            up = c.post("/v1/uploads", headers=h, json={
                "filename": "scan.ply", "size_bytes": len(data),
                "sha256": hashlib.sha256(data).hexdigest()}).json()
            for n in (1, 2):
                r = c.put(f"/v1/uploads/{up['id']}/parts/{n}", headers=h,
                          content=data[(n - 1) * PART:n * PART])
                assert r.status_code == 200, r.text
        answers: list[object] = []

        def commit() -> None:
            try:
                answers.append(httpx.post(f"{url}/v1/uploads/{up['id']}/commit", headers=h,
                                          timeout=120))
            except httpx.HTTPError as exc:
                answers.append(exc)

        committing = threading.Thread(target=commit, daemon=True)
        committing.start()
        wait_for(lambda: stopped(doomed.proc.pid), timeout=60, interval=0.05,
                 what=f"the API to stop at {step}")
        os.kill(doomed.proc.pid, signal.SIGKILL)
        doomed.proc.wait(timeout=10)
        committing.join(timeout=30)
        assert len(answers) == 1 and isinstance(answers[0], httpx.HTTPError), answers
    finally:
        doomed.stop()

    # what the crash left: the step's own state, as the test names it
    key = f"teams/{_team_id}/uploads/{up['id']}/scan.ply"
    joined, parts = LEFT_BEHIND[step]
    if not isinstance(store, LocalStore) and step == faults.COMPLETE_JOINED:
        parts = False
    assert store.exists(key) == joined
    assert _parts_left(store, key, _multipart_id(settings, up["id"])) == parts

    with httpx.Client(base_url=survivor, timeout=60) as c:
        row = c.get(f"/v1/uploads/{up['id']}", headers=h).json()
        assert row["state"] == "created", row  # the row is written last: not stuck
        # the client does not know how far the commit got: it sends the last part again
        r = c.put(f"/v1/uploads/{up['id']}/parts/2", headers=h, content=data[PART:])
        assert r.status_code in (200, 409), r.text
        for _ in range(2):  # then commits; a second commit changes nothing
            r = c.post(f"/v1/uploads/{up['id']}/commit", headers=h)
            assert r.status_code == 200, r.text
            assert r.json()["state"] == "committed"
            assert r.json()["size_bytes"] == len(data)
        events = c.get("/v1/audit", headers=op, params={
            "action": "upload.commit", "target_id": up["id"]}).json()["items"]
    assert len(events) == 1, events
    # retention, run now (a day later for the uploads' age), finds nothing to abort or delete
    # of this upload, and sweeps what the killed process left in the local store's tmp/
    report = _retention(settings, store)
    assert up["id"] not in report.uploads_aborted and key not in report.objects_deleted
    if step == faults.COMPLETE_ENDED:  # the ended upload's folder the killed API left
        assert [n[:5] for n in report.tmp_removed] == ["done-"], report
    assert store.get_bytes(key) == data  # nothing lost
    assert store.list_multipart(f"teams/{_team_id}/") == []
    if isinstance(store, LocalStore):
        assert not any(store.root.joinpath("multipart").iterdir())
        assert [p.name for p in store.root.joinpath("tmp").iterdir()] == []
    print(f"{backend}, killed at {step}: object {'joined' if joined else 'not joined'}, "
          f"parts {'kept' if parts else 'gone'}; committed after the restart")


def _multipart_id(settings: Settings, upload_id: str) -> str:
    from sqlalchemy.orm import Session

    from pirqa.db import Upload, make_engine

    engine = make_engine(settings.database_url)
    try:
        with Session(engine) as session:
            return session.get(Upload, upload_id).multipart_id or ""
    finally:
        engine.dispose()


def _retention(settings: Settings, store):
    from datetime import timedelta

    from sqlalchemy.orm import Session

    from pirqa.db import make_engine, utcnow
    from pirqa.retention import run_retention

    engine = make_engine(settings.database_url)
    try:
        with Session(engine) as session:
            return run_retention(session, store, upload_retention_s=86400,
                                 now=utcnow() + timedelta(days=1, minutes=1))
    finally:
        engine.dispose()
