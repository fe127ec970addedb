"""Failed authentications are rate-limited per client address with a token bucket.

Each address has a bucket of ``burst`` tokens that refills at ``per_minute`` tokens a minute;
a failed authentication takes one. While the bucket is empty, *every* request of that address
that presents a key gets 429 with ``Retry-After`` before its key is looked at, so a client
guessing keys learns nothing more until the bucket refills (a valid key from the same address
waits too: the price of not being an oracle). Requests without a key are not counted.

The buckets live in Redis when the API has one (several API processes then share them, and a
restart does not reset them), else in the API process (the embedded default). If Redis stops
answering, the in-process buckets take over until it is back: the limiter never fails a
request by itself.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from typing import Any

log = logging.getLogger("pirqa.api.ratelimit")

# token bucket in one round trip: KEYS[1] bucket; ARGV now, burst, rate/s, take (0 or 1).
# Returns {allowed (1/0), seconds until one token}
_LUA = """
local t = redis.call('HMGET', KEYS[1], 'tokens', 'ts')
local now, burst, rate, take = tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3]),
  tonumber(ARGV[4])
local tokens, ts = tonumber(t[1]), tonumber(t[2])
if tokens == nil then tokens, ts = burst, now end
tokens = math.min(burst, tokens + math.max(0, now - ts) * rate)
local allowed = 1
if tokens < 1 then allowed = 0 elseif take > 0 then tokens = tokens - take end
redis.call('HSET', KEYS[1], 'tokens', tokens, 'ts', now)
redis.call('EXPIRE', KEYS[1], math.ceil(burst / rate) + 60)
local wait = 0
if tokens < 1 then wait = (1 - tokens) / rate end
return {allowed, tostring(wait)}
"""


class _Buckets:
    """In-process token buckets, at most ``max_clients`` of them (least recently used go)."""

    def __init__(self, *, burst: int, per_minute: int, max_clients: int = 100_000) -> None:
        self.burst, self.rate = float(burst), per_minute / 60.0
        self.max_clients = max_clients
        self._state: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def step(self, client: str, *, take: int, now: float | None = None) -> tuple[bool, float]:
        now = time.time() if now is None else now
        with self._lock:
            tokens, ts = self._state.pop(client, (self.burst, now))
            tokens = min(self.burst, tokens + max(0.0, now - ts) * self.rate)
            allowed = tokens >= 1
            if allowed and take:
                tokens -= take
            self._state[client] = (tokens, now)
            while len(self._state) > self.max_clients:
                self._state.popitem(last=False)
        wait = (1 - tokens) / self.rate if tokens < 1 else 0.0
        return allowed, wait


class AuthRateLimiter:
    """``blocked(addr)`` before checking a key, ``failed(addr)`` after a bad one."""

    def __init__(self, *, burst: int, per_minute: int, redis_url: str = "") -> None:
        self.burst, self.per_minute = burst, per_minute
        self._local = _Buckets(burst=burst, per_minute=per_minute)
        self._redis: Any = None
        self._script: Any = None
        if redis_url:
            import redis

            self._redis = redis.Redis.from_url(redis_url, socket_timeout=1,
                                               socket_connect_timeout=1)
            self._script = self._redis.register_script(_LUA)

    @property
    def backend(self) -> str:
        return "redis" if self._redis is not None else "memory"

    def _step(self, client: str, take: int) -> tuple[bool, float]:
        if self._redis is not None:
            import redis

            try:
                key = f"pirqa:authfail:{client}"
                if not take:  # a look only: one read, no script, no write
                    return self._peek(*self._redis.hmget(key, "tokens", "ts"))
                allowed, wait = self._script(
                    keys=[key], args=[time.time(), self.burst, self.per_minute / 60.0, take])
                return bool(int(allowed)), float(wait)
            except redis.RedisError as exc:
                log.warning("rate limiter: Redis unreachable (%s); counting in-process", exc)
        return self._local.step(client, take=take)

    def _peek(self, tokens: Any, ts: Any) -> tuple[bool, float]:
        """The Lua script's answer for take = 0, from the bucket's stored fields."""
        if tokens is None or ts is None:
            return True, 0.0  # no failures on record
        rate = self.per_minute / 60.0
        tokens = min(float(self.burst),
                     float(tokens) + max(0.0, time.time() - float(ts)) * rate)
        return tokens >= 1, ((1 - tokens) / rate if tokens < 1 else 0.0)

    def blocked(self, client: str) -> int | None:
        """Seconds to wait when ``client`` has used up its failures, else None."""
        allowed, wait = self._step(client, 0)
        return None if allowed else max(1, math.ceil(wait))

    def failed(self, client: str) -> None:
        """Count one failed authentication of ``client``."""
        self._step(client, 1)


def from_settings(settings: Any) -> AuthRateLimiter:
    return AuthRateLimiter(burst=settings.auth_fail_burst,
                           per_minute=settings.auth_fail_per_minute,
                           redis_url=settings.ratelimit_redis_url)
