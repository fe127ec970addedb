"""Inference tasks (queue ``inference``): the device probe; the completion is in completion.py.

The worker holds one GPU and runs one task at a time (``--concurrency 1``). CUDA must not be
initialised before Celery forks its pool child, so nothing here imports torch at module level:
:func:`pirqa.worker.runtime.device` does it lazily inside the child, on first use.
"""

from __future__ import annotations

from typing import Any

from pirqa.queue.app import app
from pirqa.worker.runtime import device_info


@app.task(name="pirqa.inference.device", bind=True, ignore_result=False, acks_late=False)
def device(self: Any) -> dict[str, Any]:
    """Report the device this worker's child runs models on (initialises it lazily)."""
    return device_info()
