"""Inference tasks (queue ``inference``). The completion task arrives with its own issue.

The worker holds one GPU and runs one task at a time (``--concurrency 1``). CUDA must not be
initialised before Celery forks its pool child, so nothing here imports torch at module level:
:func:`services.inferencer.runtime.device` does it lazily inside the child, on first use.
"""

from __future__ import annotations

from typing import Any

from pirqa.queue import app
from services.inferencer.runtime import device_info


@app.task(name="pirqa.inference.device", bind=True, ignore_result=False, acks_late=False)
def device(self: Any) -> dict[str, Any]:
    """Report the device this worker's child runs models on (initialises it lazily)."""
    return device_info()
