"""The broker, inspected: queue depths and the messages still waiting."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

from pirqa.config import Settings
from pirqa.queue.app import ALL_QUEUES, QUEUES, broker_folders, current_settings

# Redis stores a message with priority n > 0 under "<queue>\x06\x16<n>"
_REDIS_PRIORITY_SEP = "\x06\x16"
_REDIS_PRIORITY_STEPS = (0, 3, 6, 9)

def _redis_client(url: str) -> Any:
    import redis

    return redis.Redis.from_url(url, socket_timeout=2, socket_connect_timeout=2)


def _redis_keys(queue: str) -> list[str]:
    return [queue] + [f"{queue}{_REDIS_PRIORITY_SEP}{p}" for p in _REDIS_PRIORITY_STEPS[1:]]


def _fs_messages(settings: Settings, queue: str) -> list[Path]:
    folder = broker_folders(settings)["queue"]
    suffix = f".{queue}.msg"
    try:
        return [folder / n for n in os.listdir(folder) if n.partition(".")[2] == suffix[1:]]
    except FileNotFoundError:
        return []


def queue_depths(settings: Settings | None = None) -> dict[str, int]:
    """Return ``{queue: messages waiting}`` (Redis list lengths, or embedded message files)."""
    settings = settings or current_settings()
    if settings.embedded_broker:
        return {q: len(_fs_messages(settings, q)) for q in ALL_QUEUES}
    client = _redis_client(settings.broker_url)
    try:
        pipe = client.pipeline()
        for q in ALL_QUEUES:
            for key in _redis_keys(q):
                pipe.llen(key)
        counts = pipe.execute()
    finally:
        client.close()
    per = len(_REDIS_PRIORITY_STEPS)
    return {q: int(sum(counts[i * per:(i + 1) * per])) for i, q in enumerate(ALL_QUEUES)}


def _message_task_id(raw: bytes | str) -> str | None:
    try:
        message = json.loads(raw)
    except (ValueError, TypeError):
        return None
    headers = message.get("headers") or {}
    return headers.get("id") or (message.get("properties") or {}).get("correlation_id")


def waiting_task_ids(settings: Settings | None = None) -> set[str]:
    """Return the task ids of every message waiting in a job queue (not yet delivered)."""
    settings = settings or current_settings()
    ids: set[str] = set()
    if settings.embedded_broker:
        for q in QUEUES:
            for path in _fs_messages(settings, q):
                with contextlib.suppress(OSError):
                    tid = _message_task_id(path.read_bytes())
                    if tid:
                        ids.add(tid)
        return ids
    client = _redis_client(settings.broker_url)
    try:
        for q in QUEUES:
            for key in _redis_keys(q):
                for raw in client.lrange(key, 0, -1):
                    tid = _message_task_id(raw)
                    if tid:
                        ids.add(tid)
    finally:
        client.close()
    return ids

