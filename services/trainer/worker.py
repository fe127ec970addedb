"""The training worker's entry point, and the maintenance worker's.

``pirqa worker --queues training`` and ``pirqa beat`` (queue ``maintenance``) run
``celery -A services.trainer.worker worker``. The maintenance queue carries the library's
reconciler and retention sweep and this service's training schedule, so the one process that
runs beat consumes it with the trainer's tasks registered (no torch: the pool child loads it).
"""

from pirqa import retention  # noqa: F401 - registers the retention sweep
from pirqa.config import get_settings
from pirqa.queue import reconciler  # noqa: F401 - registers the reconciler
from pirqa.queue.app import configure
from services.trainer import tasks  # noqa: F401 - registers the training tasks

app = configure(get_settings())
