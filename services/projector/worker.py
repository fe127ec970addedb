"""The projection worker's entry point: ``celery -A services.projector.worker worker``.

``pirqa worker --queues projection`` runs it. It lists the task modules this worker runs and
configures the one Celery app from the process's settings.
"""

from pirqa.config import get_settings
from pirqa.queue.app import configure
from services.projector import tasks  # noqa: F401 - registers the projection tasks

app = configure(get_settings())
