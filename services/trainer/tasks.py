"""Training tasks (queue ``training``). Patch-bank indexing and training come with their issue.

Like the inferencer, the trainer holds a GPU per worker process and initialises it lazily in
the pool child (:mod:`services.inferencer.runtime`).
"""

from __future__ import annotations

from typing import Any

from pirqa.queue import app
from services.inferencer.runtime import device_info


@app.task(name="pirqa.training.device", bind=True, ignore_result=False, acks_late=False)
def device(self: Any) -> dict[str, Any]:
    """Report the device this worker's child trains on (initialises it lazily)."""
    return device_info()
