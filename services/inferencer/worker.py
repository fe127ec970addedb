"""The inference worker's entry point: ``celery -A services.inferencer.worker worker``.

``pirqa worker --queues inference`` runs it. It lists the task modules this worker runs and
configures the one Celery app from the process's settings (no torch: the pool child loads it).
"""

from pirqa.config import get_settings
from pirqa.queue.app import configure
from services.inferencer import completion, tasks  # noqa: F401 - registers the tasks

app = configure(get_settings())
