"""Worker process hooks: a ``/metrics`` server in the main process, clean state in each child.

Registered on the one app when :mod:`pirqa.queue` is imported (the package imports this
module), so every ``celery worker`` of an entry point has them.
"""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Any

from celery import bootsteps, signals

from pirqa import metrics
from pirqa.queue.app import _resources, app, current_settings
from pirqa.queue.broker import queue_depths

log = logging.getLogger("pirqa.queue")


class MetricsServer(bootsteps.StartStopStep):
    """Serve ``/metrics`` from the worker's main process (``--metrics-port``, 0: off)."""

    def __init__(self, parent: Any, metrics_port: int | None = None, **options: Any) -> None:
        super().__init__(parent, **options)
        self.port = int(metrics_port or 0)
        self.server: Any = None

    def start(self, parent: Any) -> None:
        if self.port:
            self.server = metrics.start_metrics_server(
                self.port, queue_depth=lambda: queue_depths(current_settings()))
            log.info("metrics on port %d", self.port)

    def stop(self, parent: Any) -> None:
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.shutdown()
            self.server = None


def _add_worker_options() -> None:
    import click

    app.user_options["worker"].add(click.Option(
        ("--metrics-port",), type=int, default=0, show_default=True,
        help="Serve Prometheus /metrics on this port from the worker's main process (0: off)."))
    app.steps["worker"].add(MetricsServer)


_add_worker_options()


@signals.worker_process_init.connect
def _child_started(**_: Any) -> None:
    # a prefork child must open its own connections (and CUDA, lazily, in the task)
    _resources.reset()
    _die_with_main_process()


@signals.beat_embedded_init.connect
def _beat_started(**_: Any) -> None:
    _die_with_main_process()


def _die_with_main_process() -> None:
    """An embedded worker's pool child or beat dies with the worker's main process."""
    from pirqa.queue.embedded import PARENT_PID_ENV, die_with_parent

    if os.environ.get(PARENT_PID_ENV):
        die_with_parent(os.getppid())


def _embedded_main_process() -> None:
    """The main process of an embedded worker (``pirqa serve``'s child) dies with it."""
    from pirqa.queue.embedded import PARENT_PID_ENV, die_with_parent

    parent = os.environ.get(PARENT_PID_ENV, "")
    if parent.isdigit() and os.getppid() == int(parent):
        die_with_parent(int(parent))


_embedded_main_process()


@signals.worker_process_shutdown.connect
def _child_stopped(pid: int | None = None, **_: Any) -> None:
    metrics.mark_process_dead(pid or os.getpid())

