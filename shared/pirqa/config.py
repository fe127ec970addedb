"""The one settings object of a Pirqa process.

Every service builds :class:`Settings` once at start-up (:func:`get_settings`, from the
``PIRQA_*`` environment variables) and passes plain values on to the library; library
functions never read settings themselves (STYLE.md rule 5).

With no environment at all the *embedded default* applies: SQLite under ``data_dir``, a local
folder as object store and a local broker, so ``pirqa serve`` needs no servers.
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pirqa.errors import PirqaInputError

ENV_PREFIX = "PIRQA_"

GiB = 1024**3
MiB = 1024**2
# a presigned URL is a bearer credential for one object: it must expire within minutes
MAX_PRESIGN_TTL_S = 3600


@dataclass(frozen=True)
class Settings:
    """Typed settings; each field ``name`` is read from the variable ``PIRQA_<NAME>``."""

    # where the embedded default keeps its database, objects and broker files
    data_dir: Path = field(default_factory=lambda: Path("var").resolve())
    # empty: sqlite:///<data_dir>/pirqa.db
    database_url: str = ""
    # object store; an empty endpoint selects the local-folder store under data_dir/objects
    s3_endpoint: str = ""
    s3_access_key: str = ""
    s3_secret_key: str = ""
    s3_bucket: str = "pirqa"
    s3_secure: bool = False
    s3_region: str = ""
    # the address clients reach the S3 server at, for presigned URLs ("https://files.x.org");
    # empty: s3_endpoint (right when clients and services see the server at one address)
    s3_public_endpoint: str = ""
    # Celery broker; empty selects the embedded local broker (pirqa.queue decides its form)
    broker_url: str = ""
    # uploads
    max_upload_bytes: int = 50 * 10**9
    part_size: int = 64 * MiB
    # presigned URLs open one object for this long (at most MAX_PRESIGN_TTL_S)
    presign_ttl_s: int = 300
    # retention: an upload never committed is aborted and its parts deleted after this long
    upload_retention_s: int = 7 * 24 * 3600
    retention_interval_s: int = 3600
    # HMAC key for the local store's signed URLs; empty: made once and kept in data_dir
    secret_key: str = ""
    # the top-down preview the projector renders at each commit: its longer side in pixels,
    # and how long a preview may stay pending before asking for it sends it again
    preview_max_px: int = 1024
    preview_resend_after_s: int = 600
    # jobs
    job_max_attempts: int = 3
    # the most points one job may read (checked from the file's header before decoding; a
    # team's quota_job_points can lower it): about 24 bytes a point in memory, more with extras
    max_job_points: int = 40_000_000
    # the most points an index job may write into COPC: its memory stays bounded (a chunk and
    # a tile), but the survey is spilled to the worker's disk (about 30 bytes a point) first
    max_index_points: int = 500_000_000
    # a queued job not picked up, or a running job without heartbeat, for this long is lost
    job_lost_after_s: int = 120
    heartbeat_interval_s: int = 15
    reconcile_interval_s: int = 30
    # longer than the longest job (Redis redelivers unacknowledged messages after it)
    visibility_timeout_s: int = 12 * 3600
    task_soft_time_limit_s: int = 6 * 3600
    task_time_limit_s: int = 6 * 3600 + 600
    # failed authentications per client address: a burst, then this many a minute (429 after)
    auth_fail_burst: int = 20
    auth_fail_per_minute: int = 10
    # where the rate limiter keeps its buckets: a redis:// URL; empty: the broker's Redis when
    # the broker is Redis, else in the API process (the embedded default)
    ratelimit_url: str = ""
    # Retry-After (seconds) of a 429 for a team over its job quota
    quota_retry_after_s: int = 30
    # the web app's job event stream ends after this long (the browser reconnects)
    events_max_s: float = 300.0
    # webhooks: a delivery is tried this many times, waiting backoff * 2**(n-1) s between
    # tries (capped at an hour), each POST given timeout seconds; the API looks for due
    # deliveries every interval seconds
    webhook_max_attempts: int = 8
    webhook_backoff_s: float = 5.0
    webhook_timeout_s: float = 10.0
    webhook_interval_s: float = 1.0
    # webhooks post only to public addresses; these hosts, addresses or CIDR networks
    # (comma-separated) may be private ("hooks.lan,10.20.0.0/16,127.0.0.1")
    webhook_allow_hosts: tuple[str, ...] = ()
    # API
    host: str = "127.0.0.1"
    port: int = 8000
    api_workers: int = 1  # API processes (uvicorn workers) behind the one port
    # database connections per API process: as many as its request threads (40), so that a
    # burst of requests never waits for a connection (PostgreSQL's default limit is 100)
    db_pool_size: int = 20
    db_max_overflow: int = 20
    log_level: str = "info"
    # addresses of the reverse proxies whose X-Forwarded-For is believed (comma-separated, or
    # "*"); empty: none, the client's address is the connection's
    forwarded_allow_ips: str = ""
    # the team whose operators manage the institution's shared model (empty: nobody over
    # the API); other teams' operators manage only their own team's versions
    institution_team: str = ""
    # the trainer: the beat submits a fine-tuning job for a scope once this many of its
    # structures have a projection the scope's last model was not trained on, checking every
    # train_schedule_interval_s; the jobs it submits use the steps, batch size, crop width,
    # generator and method below
    train_min_new_structures: int = 20
    # team ids opted in to the institution-wide model (comma-separated; empty: none)
    train_shared_teams: tuple[str, ...] = ()
    train_schedule_interval_s: int = 3600
    train_steps: int = 2000
    train_batch_size: int = 4
    train_crop_width: int = 128  # the CPU recipe's crops (issue 11)
    train_generator: str = "tiny"
    train_method: str = "ours_cpu"  # the same recipe as the shipped model and adaptation
    # where the trainer trains and evaluates: cpu, cuda, cuda:N; empty: the first visible
    # GPU, else the CPU
    train_device: str = ""
    # ranks of one training run: more than 1 runs it through torchrun (one rank per GPU the
    # trainer sees, cuda:LOCAL_RANK; gloo ranks on the CPU with PIRQA_TRAIN_DEVICE=cpu)
    train_processes: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "data_dir", Path(self.data_dir).expanduser().resolve())
        if not self.database_url:
            object.__setattr__(self, "database_url", f"sqlite:///{self.data_dir / 'pirqa.db'}")
        for name in ("max_upload_bytes", "part_size", "presign_ttl_s", "job_max_attempts",
                     "max_job_points", "max_index_points",
                     "visibility_timeout_s", "task_soft_time_limit_s", "task_time_limit_s",
                     "upload_retention_s", "retention_interval_s", "auth_fail_burst",
                     "auth_fail_per_minute", "quota_retry_after_s", "api_workers", "db_pool_size",
                     "train_min_new_structures", "train_schedule_interval_s", "train_steps",
                     "train_batch_size", "train_crop_width", "train_processes", "events_max_s",
                     "webhook_max_attempts", "webhook_backoff_s", "webhook_timeout_s",
                     "webhook_interval_s", "preview_max_px", "preview_resend_after_s"):
            if getattr(self, name) <= 0:
                raise PirqaInputError(f"must be positive, got {getattr(self, name)}",
                                      source=ENV_PREFIX + name.upper())
        if self.preview_max_px > 8192:
            raise PirqaInputError(f"a preview may have at most 8192 pixels a side, got "
                                  f"{self.preview_max_px}", source=ENV_PREFIX + "PREVIEW_MAX_PX")
        if self.presign_ttl_s > MAX_PRESIGN_TTL_S:
            raise PirqaInputError(f"presigned URLs must expire within {MAX_PRESIGN_TTL_S} s, "
                                  f"got {self.presign_ttl_s}", source=ENV_PREFIX + "PRESIGN_TTL_S")
        object.__setattr__(self, "train_shared_teams", tuple(self.train_shared_teams))
        object.__setattr__(self, "webhook_allow_hosts", tuple(self.webhook_allow_hosts))
        for entry in self.webhook_allow_hosts:
            try:
                if "/" in entry:
                    ipaddress.ip_network(entry.strip("[] "), strict=False)
            except ValueError:
                raise PirqaInputError(f"{entry!r} is not a network in CIDR form (e.g. "
                                      "10.0.0.0/8)", source=ENV_PREFIX + "WEBHOOK_ALLOW_HOSTS"
                                      ) from None
        if self.train_device and not re.fullmatch(r"cpu|cuda(:\d+)?", self.train_device):
            raise PirqaInputError(f"expected cpu, cuda or cuda:N, got {self.train_device!r}",
                                  source=ENV_PREFIX + "TRAIN_DEVICE")
        if self.train_processes > 1 and re.fullmatch(r"cuda:\d+", self.train_device):
            raise PirqaInputError("a run on several processes gives each rank its own GPU "
                                  "(cuda:LOCAL_RANK of CUDA_VISIBLE_DEVICES); set cuda or cpu, "
                                  f"not {self.train_device!r}",
                                  source=ENV_PREFIX + "TRAIN_DEVICE")
        if self.task_soft_time_limit_s > self.task_time_limit_s:
            raise PirqaInputError("the soft time limit must not exceed the hard one",
                                  source=ENV_PREFIX + "TASK_SOFT_TIME_LIMIT_S")

    @property
    def ratelimit_redis_url(self) -> str:
        """The Redis URL of the rate limiter's buckets, or '' to keep them in-process."""
        if self.ratelimit_url:
            return self.ratelimit_url
        return self.broker_url if self.broker_url.startswith(("redis://", "rediss://")) else ""

    @property
    def embedded_store(self) -> bool:
        """True when objects live in a local folder instead of an S3 server."""
        return not self.s3_endpoint

    @property
    def embedded_broker(self) -> bool:
        """True when no broker URL is set and the local broker is used."""
        return not self.broker_url

    @property
    def objects_dir(self) -> Path:
        """Root folder of the local object store."""
        return self.data_dir / "objects"

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
        """Build settings from ``PIRQA_*`` variables of ``env`` (default ``os.environ``)."""
        env = os.environ if env is None else env
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            raw = env.get(ENV_PREFIX + f.name.upper())
            if raw is not None and raw != "":
                values[f.name] = _parse(f.name, f.type, raw)
        values.update(overrides)
        return cls(**values)

    def replace(self, **changes: Any) -> Settings:
        """Return a copy with some fields changed (tests use this)."""
        if "data_dir" in changes and "database_url" not in changes and self.database_url == (
            f"sqlite:///{self.data_dir / 'pirqa.db'}"
        ):
            changes["database_url"] = ""
        return dataclasses.replace(self, **changes)


def _parse(name: str, type_name: Any, raw: str) -> Any:
    source = ENV_PREFIX + name.upper()
    kind = str(type_name)
    if kind == "bool":
        low = raw.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise PirqaInputError(f"expected true or false, got {raw!r}", source=source)
    if kind == "int":
        try:
            return int(raw.replace("_", ""))
        except ValueError:
            raise PirqaInputError(f"expected a whole number, got {raw!r}", source=source) from None
    if kind == "float":
        try:
            return float(raw)
        except ValueError:
            raise PirqaInputError(f"expected a number, got {raw!r}", source=source) from None
    if kind == "Path":
        return Path(raw)
    if kind == "tuple[str, ...]":
        return tuple(t.strip() for t in raw.split(",") if t.strip())
    return raw.strip() if name == "train_device" else raw


def env_text(value: Any) -> str:
    """A settings value as its ``PIRQA_*`` variable's text (the inverse of the parsing)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(value)
    return str(value)


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Return the process's settings, built from the environment on first use.

    Every service calls this once at start-up, so it also installs the log redaction of
    :mod:`pirqa.redact` (no API key or URL signature reaches a log line).
    """
    from pirqa import redact

    redact.install()
    return Settings.from_env()
