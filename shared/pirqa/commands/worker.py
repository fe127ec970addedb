"""``pirqa worker`` and ``pirqa beat``: the Celery processes of the services.

``pirqa worker --queues projection,inference,training [--concurrency N]`` consumes the named
queues. Inference and training hold a GPU, so their workers run one task at a time: start one
worker per GPU (``CUDA_VISIBLE_DEVICES=<n>``) rather than raising the concurrency.

``pirqa beat`` runs the beat schedule (the reconciler) inside a small worker that consumes the
``maintenance`` queue, so that a reconcile never waits behind a long job.

Both replace the ``pirqa`` process with ``python -m celery ...`` (same pid, so container
signals reach Celery), after setting ``PROMETHEUS_MULTIPROC_DIR`` when it is not set:
``prometheus_client`` reads it at import, before any metric exists.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys

from pirqa.errors import PirqaInputError

QUEUES = ("projection", "inference", "training")
GPU_QUEUES = ("inference", "training")
# each queue's worker entry point: the module that configures the Celery app and imports the
# task modules that worker runs (the maintenance queue is consumed by the beat process)
WORKER_APPS = {"projection": "services.projector.worker",
               "inference": "services.inferencer.worker",
               "training": "services.trainer.worker",
               "maintenance": "services.trainer.worker"}


def worker_apps(queues: list[str]) -> tuple[str, tuple[str, ...]]:
    """The entry point of the first queue's worker, and those of the others to include."""
    apps = list(dict.fromkeys(WORKER_APPS[q] for q in queues))
    return apps[0], tuple(apps[1:])


def parse_queues(text: str) -> list[str]:
    """Split ``a,b`` into known queue names, refusing unknown ones."""
    names = [q.strip() for q in text.split(",") if q.strip()]
    unknown = [q for q in names if q not in (*QUEUES, "maintenance")]
    if not names or unknown:
        raise PirqaInputError(f"unknown queue(s) {', '.join(unknown) or '(none given)'}; use "
                              f"a comma-separated list of {', '.join(QUEUES)}", source="--queues")
    return list(dict.fromkeys(names))


def register(sub) -> None:
    p = sub.add_parser("worker", help="run a Celery worker for some queues")
    p.add_argument("--queues", default=",".join(QUEUES),
                   help="comma-separated queues to consume (default: all three)")
    p.add_argument("--concurrency", type=int, default=1,
                   help="tasks run at once (1; GPU queues always run 1 per worker)")
    p.add_argument("--metrics-port", type=int, default=0,
                   help="serve Prometheus /metrics on this port (0: off)")
    p.add_argument("--hostname", default=None, help="Celery node name (default: queue@host)")
    p.add_argument("--loglevel", default="INFO")
    p.set_defaults(func=run_worker)

    b = sub.add_parser("beat", help="run the beat schedule (the job reconciler)")
    b.add_argument("--metrics-port", type=int, default=0,
                   help="serve Prometheus /metrics on this port (0: off)")
    b.add_argument("--loglevel", default="INFO")
    b.set_defaults(func=run_beat)


def _exec(argv: list[str], *, role: str) -> int:
    from pirqa import faults
    from pirqa.config import get_settings

    settings = get_settings()
    if armed := faults.check_env():
        print(f"pirqa: crash test: this worker stops itself at {armed}", file=sys.stderr)
    env = dict(os.environ)
    if not env.get("PROMETHEUS_MULTIPROC_DIR"):
        folder = settings.data_dir / "metrics" / f"{role}-{os.getpid()}"
        folder.mkdir(parents=True, exist_ok=True)
        env["PROMETHEUS_MULTIPROC_DIR"] = str(folder)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvpe(argv[0], argv, env)
    return 0  # not reached


def run_worker(args: argparse.Namespace) -> int:
    from pirqa.queue.embedded import worker_argv

    queues = parse_queues(args.queues)
    if args.concurrency < 1:
        raise PirqaInputError(f"must be at least 1, got {args.concurrency}",
                              source="--concurrency")
    gpu = [q for q in queues if q in GPU_QUEUES]
    if gpu and args.concurrency > 1:
        raise PirqaInputError(f"queue(s) {', '.join(gpu)} run one task per GPU: start one "
                              "worker per GPU (CUDA_VISIBLE_DEVICES=n) instead of raising "
                              "--concurrency", source="--concurrency")
    hostname = args.hostname or f"{'+'.join(queues)}@{socket.gethostname()}"
    app, include = worker_apps(queues)
    argv = worker_argv(queues, app=app, include=include, concurrency=args.concurrency,
                       hostname=hostname, loglevel=args.loglevel, metrics_port=args.metrics_port)
    return _exec(argv, role="worker")


def run_beat(args: argparse.Namespace) -> int:
    from pirqa.config import get_settings
    from pirqa.queue.app import MAINTENANCE_QUEUE
    from pirqa.queue.embedded import worker_argv

    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    argv = worker_argv([MAINTENANCE_QUEUE], app=WORKER_APPS[MAINTENANCE_QUEUE], concurrency=1,
                       hostname=f"beat@{socket.gethostname()}", loglevel=args.loglevel,
                       beat=True, schedule=str(settings.data_dir / "beat-schedule"),
                       metrics_port=args.metrics_port)
    return _exec(argv, role="beat")
