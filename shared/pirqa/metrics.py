"""Prometheus metrics of every Pirqa process, safe across processes.

All metrics live here so the API, the workers and the dashboard agree on their names. They are
multiprocess-safe: when ``PROMETHEUS_MULTIPROC_DIR`` is set *before* this module (or
``prometheus_client``) is first imported, every process writes its values to files in that
folder and :func:`metrics_response` / :func:`start_metrics_server` add them up (Celery's prefork
children, uvicorn workers). Without it the values live in the process, which is what a single
process needs.

Labels are low-cardinality on purpose: job kinds, stages, queues, statuses and route templates,
never job or team ids.

The API mounts the HTTP metrics with :func:`instrument_app` (which also serves ``/metrics``
when the app has no such route); a worker serves its own with :func:`start_metrics_server`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily

PREFIX = "pirqa_"

# the folder may sit on a fresh tmpfs: make it before the first metric writes its file
if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
    os.makedirs(os.environ["PROMETHEUS_MULTIPROC_DIR"], exist_ok=True)

# seconds: requests are fast, jobs take minutes to hours
HTTP_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
JOB_BUCKETS = (1, 5, 15, 30, 60, 120, 300, 600, 1200, 1800, 3600, 7200, 4 * 3600, 8 * 3600,
               12 * 3600, 24 * 3600)

HTTP_REQUESTS = Counter(
    PREFIX + "http_requests", "HTTP requests answered, by method, route template and status.",
    ["method", "route", "status"])
HTTP_LATENCY = Histogram(
    PREFIX + "http_request_duration_seconds", "HTTP request latency by method and route template.",
    ["method", "route"], buckets=HTTP_BUCKETS)
JOBS_SUBMITTED = Counter(
    PREFIX + "jobs_submitted", "Jobs handed to the queue, by kind.", ["kind"])
JOBS_FINISHED = Counter(
    PREFIX + "jobs_finished", "Jobs that reached a final state, by kind and status.",
    ["kind", "status"])
JOB_DURATION = Histogram(
    PREFIX + "job_duration_seconds", "Wall time of one job attempt, by kind and final status.",
    ["kind", "status"], buckets=JOB_BUCKETS)
STAGE_DURATION = Histogram(
    PREFIX + "job_stage_duration_seconds", "Wall time of one stage of a job, by kind and stage.",
    ["kind", "stage"], buckets=JOB_BUCKETS)
JOBS_IN_PROGRESS = Gauge(
    PREFIX + "jobs_in_progress", "Jobs being worked on right now, by kind.", ["kind"],
    multiprocess_mode="livesum")
TASK_RETRIES = Counter(
    PREFIX + "task_retries", "Attempts retried after a transient storage or database fault.",
    ["kind", "reason"])
RECONCILER_ACTIONS = Counter(
    PREFIX + "reconciler_actions",
    "Jobs the reconciler acted on: requeued (message lost, worker lost) or failed.",
    ["action"])
POINTS_PROCESSED = Counter(
    PREFIX + "points_processed", "Cloud points read by jobs, by kind.", ["kind"])
BYTES_MOVED = Counter(
    PREFIX + "bytes_moved", "Bytes moved to or from the object store, by direction.",
    ["direction"])
LAST_SUCCESS = Gauge(
    PREFIX + "job_last_success_timestamp_seconds",
    "Unix time of the last job that succeeded, by kind.", ["kind"], multiprocess_mode="max")

QUEUE_DEPTH_NAME = PREFIX + "queue_depth"


def metric_names() -> set[str]:
    """Return every sample name this module can export (for dashboards and their tests)."""
    names = {QUEUE_DEPTH_NAME}
    for metric in (HTTP_REQUESTS, HTTP_LATENCY, JOBS_SUBMITTED, JOBS_FINISHED, JOB_DURATION,
                   STAGE_DURATION, JOBS_IN_PROGRESS, TASK_RETRIES, RECONCILER_ACTIONS,
                   POINTS_PROCESSED, BYTES_MOVED, LAST_SUCCESS):
        for family in metric.describe():
            base = family.name
            if family.type == "counter":
                names.update({base + "_total", base + "_created"})
            elif family.type == "histogram":
                names.update({base + "_bucket", base + "_count", base + "_sum",
                              base + "_created"})
            else:
                names.add(base)
    return names


def multiprocess_dir() -> str | None:
    """Return the multiprocess folder when multiprocess mode is on, else None."""
    return os.environ.get("PROMETHEUS_MULTIPROC_DIR") or os.environ.get("prometheus_multiproc_dir")


# ---------------------------------------------------------------------------------------------
# queue depth, read from the broker at scrape time


class QueueDepthCollector:
    """Collect the number of waiting messages of each queue straight from the broker.

    Parameters
    ----------
    depth:
        A function returning ``{queue: waiting messages}``; ``pirqa.queue.queue_depths``
        reads Redis list lengths (or counts message files of the embedded broker).
    """

    def __init__(self, depth: Callable[[], dict[str, int]]) -> None:
        self._depth = depth

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily(QUEUE_DEPTH_NAME, "Messages waiting in each queue.",
                                   labels=["queue"])
        try:
            depths = self._depth()
        except Exception:  # noqa: BLE001 - a scrape must not fail because the broker is down
            depths = {}
        for queue, n in sorted(depths.items()):
            family.add_metric([queue], float(n))
        yield family

    def describe(self) -> Iterable[GaugeMetricFamily]:
        return []


def build_registry(queue_depth: Callable[[], dict[str, int]] | None = None) -> CollectorRegistry:
    """Return a registry holding this process's metrics (all processes' in multiprocess mode)."""
    path = multiprocess_dir()
    if path:
        from prometheus_client import multiprocess

        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry, path=path)
    else:
        registry = CollectorRegistry()
        registry.register(_ProcessMetrics())
    if queue_depth is not None:
        registry.register(QueueDepthCollector(queue_depth))
    return registry


class _ProcessMetrics:
    """Re-export the default registry (single-process mode) inside a fresh registry."""

    def collect(self) -> Iterator[Any]:
        yield from REGISTRY.collect()

    def describe(self) -> Iterable[Any]:
        return []


_default_queue_depth: Callable[[], dict[str, int]] | None = None


def set_queue_depth_source(depth: Callable[[], dict[str, int]] | None) -> None:
    """Make :func:`metrics_response` include the queue depth read by ``depth``."""
    global _default_queue_depth
    _default_queue_depth = depth


def render_metrics(queue_depth: Callable[[], dict[str, int]] | None = None) -> tuple[bytes, str]:
    """Return the exposition text and its content type."""
    registry = build_registry(queue_depth if queue_depth is not None else _default_queue_depth)
    return generate_latest(registry), CONTENT_TYPE_LATEST


def metrics_response(queue_depth: Callable[[], dict[str, int]] | None = None):
    """Return a Starlette response with every metric, for a ``GET /metrics`` route."""
    from starlette.responses import Response

    body, content_type = render_metrics(queue_depth)
    return Response(content=body, media_type=content_type)


def mark_process_dead(pid: int) -> None:
    """Drop a finished process's live gauges (multiprocess mode only)."""
    path = multiprocess_dir()
    if path:
        from prometheus_client import multiprocess

        multiprocess.mark_process_dead(pid, path)


def start_metrics_server(port: int, *, addr: str = "0.0.0.0",
                         queue_depth: Callable[[], dict[str, int]] | None = None):
    """Serve ``/metrics`` on ``port`` from a thread of this process; return the server.

    A Celery worker calls this in its main process: its prefork children write their values
    to the multiprocess folder and the server adds them up at each scrape.
    """
    from prometheus_client import start_http_server

    server, _thread = start_http_server(port, addr=addr, registry=build_registry(queue_depth))
    return server


def clear_multiprocess_dir(path: str | Path) -> None:
    """Remove stale value files before a fresh set of processes starts."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    for file in folder.glob("*.db"):
        file.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------
# HTTP instrumentation


def _route_template(scope: dict[str, Any]) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    if path:
        return str(path)
    endpoint = scope.get("endpoint")
    if endpoint is not None:  # a plain Starlette route without the route object in scope
        return getattr(endpoint, "__name__", "endpoint")
    return "<unmatched>"


class PrometheusMiddleware:
    """Pure ASGI middleware counting requests and timing them by route template; every
    answer carries ``Server-Timing: app;dur=<ms>``."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                # the time the API took up to its answer, for clients and load tests that
                # want the server's share of what they see (W3C Server-Timing)
                took = (time.perf_counter() - start) * 1000
                message = {**message, "headers": [*message.get("headers", ()),
                                                  (b"server-timing", b"app;dur=%.2f" % took)]}
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = _route_template(scope)
            method = scope.get("method", "GET")
            HTTP_REQUESTS.labels(method, route, str(status["code"])).inc()
            HTTP_LATENCY.labels(method, route).observe(time.perf_counter() - start)


def instrument_app(app: Any, *, metrics_path: str = "/metrics",
                   queue_depth: Callable[[], dict[str, int]] | None = None) -> Any:
    """Count and time every request of a FastAPI/Starlette app; serve ``metrics_path`` if free.

    ``queue_depth`` (default: the broker's, from :func:`pirqa.queue.queue_depths` once
    :func:`set_queue_depth_source` was called) adds ``pirqa_queue_depth`` to each scrape.
    """
    app.add_middleware(PrometheusMiddleware)
    has_route = any(getattr(r, "path", None) == metrics_path for r in app.router.routes)
    if not has_route:
        def metrics_endpoint(request: Any) -> Any:
            return metrics_response(queue_depth)

        app.add_route(metrics_path, metrics_endpoint, methods=["GET"], include_in_schema=False)
    return app


# ---------------------------------------------------------------------------------------------
# job helpers used by the shared task base (pirqa.queue)


def job_started(kind: str) -> None:
    JOBS_IN_PROGRESS.labels(kind).inc()


def job_ended(kind: str, status: str, seconds: float) -> None:
    """Record the end of one attempt; ``status`` is succeeded, failed, cancelled or retried."""
    JOBS_IN_PROGRESS.labels(kind).dec()
    JOB_DURATION.labels(kind, status).observe(seconds)
    if status in ("succeeded", "failed", "cancelled"):
        JOBS_FINISHED.labels(kind, status).inc()
    if status == "succeeded":
        LAST_SUCCESS.labels(kind).set(time.time())


def parse_exposition(text: str) -> dict[str, list[tuple[dict[str, str], float]]]:
    """Parse Prometheus text into ``{sample name: [(labels, value), ...]}`` (tests, bench)."""
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, list[tuple[dict[str, str], float]]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out.setdefault(sample.name, []).append((dict(sample.labels), float(sample.value)))
    return out


def dashboard_metric_names(dashboard: dict[str, Any]) -> set[str]:
    """Return the ``pirqa_*`` names used in a Grafana dashboard's queries."""
    import re

    text = json.dumps(dashboard)
    return set(re.findall(r"\bpirqa_[a-z0-9_]+", text))
