"""Per-process GPU state of a model worker, created lazily after the pool has forked.

A CUDA context does not survive ``fork``: a parent that touched CUDA hands its children a
broken one. The Celery parent therefore never imports torch; each pool child picks its device
and loads its models on first use and keeps them for the next tasks. Used by the inference and
the training workers.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from typing import Any

_lock = threading.Lock()
_state: dict[str, Any] = {}


def device() -> Any:
    """The torch device of this process: the first visible GPU, else the CPU."""
    with _lock:
        if _state.get("pid") != os.getpid():
            import torch

            _state.clear()
            _state["pid"] = os.getpid()
            _state["device"] = torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
        return _state["device"]


def cached_model(key: str, load: Callable[[Any], Any], *, keep: int | None = None) -> Any:
    """Return the model ``key`` of this process, building it with ``load(device)`` once.

    With ``keep``, at most that many models stay loaded: the oldest ones are dropped first.
    """
    dev = device()
    with _lock:
        models = _state.setdefault("models", {})
        if key not in models:
            models[key] = load(dev)
        model = models[key]
        while keep is not None and len(models) > keep:  # insertion order: oldest first
            models.pop(next(iter(models)))
        return model


def device_info() -> dict[str, Any]:
    """Where this process runs models, for health checks and tests."""
    import torch

    dev = device()
    info: dict[str, Any] = {"pid": os.getpid(), "device": str(dev),
                            "cuda_available": bool(torch.cuda.is_available()),
                            "visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES")}
    if dev.type == "cuda":
        info["name"] = torch.cuda.get_device_name(dev)
        info["memory_bytes"] = int(torch.cuda.get_device_properties(dev).total_memory)
    return info
