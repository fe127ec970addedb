"""The integration fixtures' processes die with pytest, even when pytest is killed with -9.

A suite run stopped with ``pkill`` on pytest ran no teardown: two Celery training workers
and two SeaweedFS servers stayed alive, kept consuming from a Redis database number, and
broke the next run once it locked that number again. Here a child pytest starts the whole
``stack`` (SeaweedFS, four Celery workers with their pool children and beat) and ``live_api``,
is killed with -9, and not one of the processes it started may survive.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest
from fixtures_services import (
    PG_ADMIN_URL,
    children,
    create_database,
    descendants,
    drop_database,
    kill9_alone,
    lock_redis_db,
    lock_token,
    running,
    spawn,
    stop_process,
    tail,
    unlock_redis_db,
    wait_for,
)

pytestmark = pytest.mark.integration

HERE = Path(__file__).resolve().parent

CHILD_TEST = """
import json, os, sys, time
from pathlib import Path

sys.path.insert(0, {here!r})
from fixtures_services import live_api, redis_db, seaweed, stack  # noqa: F401


def test_hold_the_stack(stack, live_api, redis_db):
    from fixtures_services import lock_token

    token = lock_token(redis_db)
    facts = {{"pid": os.getpid(), "database_url": stack.database_url, "redis_db": redis_db,
             "token": token, "weed": stack.s3.proc.pid,
             "procs": {{name: p.proc.pid for name, p in stack.procs.items()}}}}
    tmp = Path({out!r} + ".tmp")
    tmp.write_text(json.dumps(facts))
    tmp.rename({out!r})
    time.sleep(900)  # killed long before
"""


def _database_exists(url: str) -> bool:
    import psycopg

    with psycopg.connect(PG_ADMIN_URL) as conn:
        return conn.execute("SELECT 1 FROM pg_database WHERE datname = %s",
                            (url.rsplit("/", 1)[1],)).fetchone() is not None


def test_kill9_of_pytest_leaves_none_of_its_fixture_processes(tmp_path: Path) -> None:
    out = tmp_path / "facts.json"
    test_file = tmp_path / "test_child.py"
    test_file.write_text(textwrap.dedent(CHILD_TEST.format(here=str(HERE), out=str(out))))
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    log = tmp_path / "child.log"
    with open(log, "wb") as f:
        child = spawn([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                       "-c", str(tmp_path / "pytest.ini"), "--rootdir", str(tmp_path),
                       "--basetemp", str(tmp_path / "basetemp"), str(test_file)],
                      stdout=f, stderr=subprocess.STDOUT, cwd=tmp_path)
    family: set[int] = set()
    facts: dict = {}
    try:
        def started() -> bool:
            if child.poll() is not None:
                raise RuntimeError(f"the child pytest exited with {child.returncode}:\n"
                                   f"{tail(log)}")
            return out.exists()

        wait_for(started, timeout=300, interval=0.5, what="the child pytest's stack")
        facts = json.loads(out.read_text())
        time.sleep(2)  # the last pool children are up
        family = descendants(child.pid)
        started_pids = {facts["weed"], *facts["procs"].values()}
        assert started_pids <= family, (started_pids, family)
        # every Celery worker has its pool child, the beat worker its beat process too
        for name, pid in facts["procs"].items():
            if name != "api":
                assert children(pid), f"the {name} worker has no pool child"
        assert len(family) >= 11, family  # weed, api, 4 workers, 4 pool children, beat
        took = kill9_alone(child, family, what="every process of the killed pytest to die")
        print(f"kill -9 of pytest: {len(family)} processes under it, all gone in {took:.1f} s")
        # its Redis database is free at once (not after the lock's hour), for the next run
        n, mine = facts["redis_db"], uuid.uuid4().hex
        assert lock_token(n) == facts["token"]
        assert lock_redis_db(mine, numbers=[n]) == n
        facts["token"] = mine  # unlocked below
        # and the next database made drops the killed run's
        assert _database_exists(facts["database_url"])
        drop_database(create_database("pirqa_probe"))
        assert not _database_exists(facts["database_url"])
    finally:
        for pid in family:  # only processes this test's child started
            if running(pid):
                os.kill(pid, signal.SIGKILL)
        stop_process(child, timeout=2, group=False)
        if facts:
            drop_database(facts["database_url"])
            unlock_redis_db(facts["redis_db"], facts["token"])


def test_every_process_the_suite_and_the_benchmarks_start_goes_through_spawn() -> None:
    """A new fixture or benchmark that starts a server with ``subprocess.Popen`` directly
    would outlive a killed pytest again: only :func:`fixtures_services.spawn` may call it
    (``subprocess.run`` waits for its child, so it cannot leave one behind)."""
    import re

    repo = HERE.parents[1]
    found = [f"{path.relative_to(repo)}:{n}"
             for folder in (HERE, repo / "bench") for path in sorted(folder.rglob("*.py"))
             for n, line in enumerate(path.read_text().splitlines(), 1)
             if re.search(r"\bPopen\(", line) and path.name != "fixtures_services.py"]
    assert found == [], found
    spawn_source = (HERE / "fixtures_services.py").read_text()
    assert len(re.findall(r"\bPopen\(", spawn_source)) == 1  # spawn's own
