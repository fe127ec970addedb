"""The in-process token bucket of the failed-authentication limiter (the embedded default)."""

from __future__ import annotations

from services.api.ratelimit import AuthRateLimiter, _Buckets


def test_a_burst_then_the_refill_rate() -> None:
    b = _Buckets(burst=3, per_minute=60)  # one token a second
    t = 1000.0
    assert [b.step("a", take=1, now=t)[0] for _ in range(3)] == [True, True, True]
    allowed, wait = b.step("a", take=0, now=t)
    assert not allowed and abs(wait - 1.0) < 1e-9
    # half a second later: still empty; a second later: one more failure allowed
    assert not b.step("a", take=0, now=t + 0.5)[0]
    assert b.step("a", take=1, now=t + 1.0)[0]
    assert not b.step("a", take=0, now=t + 1.0)[0]
    # a long pause refills to the burst, never beyond
    assert [b.step("a", take=1, now=t + 100)[0] for _ in range(4)] == [True, True, True, False]
    # other clients have their own buckets
    assert b.step("b", take=0, now=t)[0]


def test_the_number_of_clients_kept_is_bounded() -> None:
    b = _Buckets(burst=1, per_minute=1, max_clients=100)
    for i in range(1000):
        b.step(f"10.0.{i // 256}.{i % 256}", take=1, now=0.0)
    assert len(b._state) == 100
    # the most recent ones are kept (blocked), the oldest forgotten (full again)
    assert not b.step("10.0.3.231", take=0, now=0.0)[0]
    assert b.step("10.0.0.0", take=0, now=0.0)[0]


def test_blocked_answers_whole_seconds_to_wait() -> None:
    limiter = AuthRateLimiter(burst=2, per_minute=6)  # a token every 10 s
    assert limiter.backend == "memory"
    assert limiter.blocked("x") is None
    limiter.failed("x")
    limiter.failed("x")
    wait = limiter.blocked("x")
    assert wait is not None and 9 <= wait <= 10
    assert limiter.blocked("y") is None
