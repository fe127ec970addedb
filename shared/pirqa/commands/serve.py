"""``pirqa serve [--host H] [--port P]``: migrate the database, then run the API.

On the embedded default (no broker configured) the job workers start with it, as child
processes (:func:`pirqa.queue.start_embedded_workers`), and stop when it stops.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import sys
from pathlib import Path
from typing import TypedDict

log = logging.getLogger("pirqa.serve")

# idle keep-alive connections stay open this long (uvicorn's default, 5 s, is shorter than
# a polling client's pause plus a proxy's: a client reusing a connection the server is just
# closing sees a reset)
KEEP_ALIVE_S = 75


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the HTTP API (and, on the embedded default, workers)")
    p.add_argument("--host", default=None, help="address to listen on (default PIRQA_HOST or "
                                                "127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default PIRQA_PORT or 8000)")
    p.add_argument("--workers", choices=("auto", "yes", "no"), default="auto",
                   help="start embedded job workers: auto = when no broker is configured")
    p.add_argument("--api-workers", type=int, default=None, metavar="N",
                   help="API processes sharing the port (default PIRQA_API_WORKERS or 1; "
                        "about one per core on a PostgreSQL installation)")
    p.set_defaults(func=run)


def start_workers(settings):
    """Start the embedded workers (one per queue, and beat); return their handle."""
    from pirqa.commands.worker import WORKER_APPS
    from pirqa.queue.embedded import start_embedded_workers

    return start_embedded_workers(settings, apps=WORKER_APPS)


class _Terminated(Exception):
    """SIGTERM arrived; uvicorn re-raises it after its own shutdown, and we stop the workers."""


def _on_sigterm(_signum: int, _frame: object) -> None:
    raise _Terminated


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from pirqa.config import get_settings

    settings = get_settings()
    from pirqa import faults

    if armed := faults.check_env():
        print(f"pirqa: crash test: this process stops itself at {armed}", file=sys.stderr)
    api_workers = args.api_workers if args.api_workers is not None else settings.api_workers
    if api_workers < 1:
        print("pirqa: error: --api-workers must be at least 1", file=sys.stderr)
        return 2
    if api_workers > 1 and settings.database_url.startswith("sqlite"):
        print("pirqa: error: several API processes need PostgreSQL (PIRQA_DATABASE_URL); the "
              "embedded SQLite database takes one", file=sys.stderr)
        return 2
    metrics_dir = _share_metrics(settings)
    # after _share_metrics: the API imports the queue, which imports prometheus_client
    from pirqa.db import init_db
    from services.api.main import create_app

    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    init_db(settings.database_url)
    app = create_app(settings) if api_workers == 1 else None
    want_workers = args.workers == "yes" or (args.workers == "auto" and settings.embedded_broker)
    workers = start_workers(settings) if want_workers else None
    host = args.host or settings.host
    port = args.port if args.port is not None else settings.port
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        print(f"pirqa API on http://{host}:{port} (database {_redact(settings.database_url)}, "
              f"{'local' if settings.embedded_store else 'S3'} object store, "
              f"{'embedded workers' if workers else 'no embedded workers'})", flush=True)
        if app is not None:
            uvicorn.Server(uvicorn.Config(app, host=host, port=port,
                                          timeout_keep_alive=KEEP_ALIVE_S,
                                          log_level=settings.log_level.lower(),
                                          **proxy_options(settings))).run()
        else:
            # each process builds its own app from the environment (engines, pools and
            # Redis clients cannot cross a fork); /metrics adds all of them up through
            # the shared PROMETHEUS_MULTIPROC_DIR; each dies with this process
            from pirqa.queue.embedded import PARENT_PID_ENV

            os.environ[PARENT_PID_ENV] = str(os.getpid())
            uvicorn.run("pirqa.commands.serve:api_process_app", factory=True, host=host,
                        port=port, workers=api_workers, timeout_keep_alive=KEEP_ALIVE_S,
                        log_level=settings.log_level.lower(), **proxy_options(settings))
    except _Terminated:
        log.info("stopping on SIGTERM")
    finally:
        signal.signal(signal.SIGTERM, previous)
        if workers is not None:
            workers.stop()
        if metrics_dir is not None:
            shutil.rmtree(metrics_dir, ignore_errors=True)
    return 0


def api_process_app():
    """The app of one of several API processes (uvicorn's factory, run in each of them).

    The process first asks to die with ``pirqa serve`` (``PR_SET_PDEATHSIG``): uvicorn's
    worker processes outlived a ``kill -9`` of it and went on answering on its port.
    """
    from pirqa.queue.embedded import PARENT_PID_ENV, die_with_parent
    from services.api.main import create_app

    parent = os.environ.get(PARENT_PID_ENV, "")
    if parent.isdigit():
        die_with_parent(int(parent))
    return create_app()


class ProxyOptions(TypedDict):
    proxy_headers: bool
    forwarded_allow_ips: str | None


def proxy_options(settings) -> ProxyOptions:
    """uvicorn's proxy-header options: trust ``X-Forwarded-For`` only from the configured
    proxies (``PIRQA_FORWARDED_ALLOW_IPS``). uvicorn's own default trusts it from 127.0.0.1,
    so any local client could dodge the failed-auth limiter, lock out any address, and forge
    the audit log's client address (issue 15)."""
    allowed = settings.forwarded_allow_ips.strip()
    return {"proxy_headers": bool(allowed), "forwarded_allow_ips": allowed or None}


def _share_metrics(settings) -> Path | None:
    """On the embedded default, let the API's /metrics add up its workers' metrics too.

    prometheus_client picks multiprocess mode from PROMETHEUS_MULTIPROC_DIR at its first
    import, so this must run before the app (and pirqa.metrics) is imported.
    """
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR") or "prometheus_client" in sys.modules:
        return None
    folder = settings.data_dir / "metrics" / f"serve-{os.getpid()}"
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob("*.db"):
        stale.unlink(missing_ok=True)
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(folder)
    return folder


def _redact(url: str) -> str:
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - only for a log line
        return "(unparsable URL)"
