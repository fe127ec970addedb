"""The database tables of Pirqa (SQLAlchemy 2 declarative models).

Every row belongs to a team (``team_id``); the only exception is a model version with
``team_id = NULL``, which the institution shares with every team. Ids are UUID strings made by
the server. Types are portable (JSON, not JSONB) so that PostgreSQL and the embedded SQLite
run the same migrations.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

ROLES = ("operator", "member", "viewer")
JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
JOB_FINISHED = ("succeeded", "failed", "cancelled")
UPLOAD_STATES = ("created", "committed", "aborted")
# the lifecycle is in pirqa.versions
MODEL_STATES = ("training", "candidate", "active", "retired", "rejected", "failed")


def new_id() -> str:
    """Return a fresh row id."""
    return str(uuid.uuid4())


def utcnow() -> datetime:
    """Return the current time, timezone-aware in UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp stored in UTC that always comes back timezone-aware (SQLite drops the zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column; use pirqa.db.utcnow()")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


# constraint names are fixed so that Alembic (batch mode on SQLite) can find them again
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON, str: String(255)}


def _id_column() -> Mapped[str]:
    return mapped_column(String(36), primary_key=True, default=new_id)


def _team_fk(*, nullable: bool = False) -> Mapped[Any]:
    return mapped_column(String(36), ForeignKey("teams.id", ondelete="CASCADE"),
                         nullable=nullable, index=True)


class Team(Base):
    __tablename__ = "teams"

    id: Mapped[str] = _id_column()
    name: Mapped[str] = mapped_column(String(100), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    # quotas (issue 6); NULL means no limit
    quota_storage_bytes: Mapped[int | None] = mapped_column(BigInteger)
    quota_running_jobs: Mapped[int | None] = mapped_column(Integer)
    quota_queued_jobs: Mapped[int | None] = mapped_column(Integer)
    # the most points one job of the team may read (issue 15); the installation's
    # PIRQA_MAX_JOB_POINTS applies on top
    quota_job_points: Mapped[int | None] = mapped_column(BigInteger)


class ApiKey(Base):
    """A Bearer key: only its sha256 is kept; ``prefix`` identifies it in listings."""

    __tablename__ = "api_keys"

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    name: Mapped[str | None] = mapped_column(String(100))
    prefix: Mapped[str] = mapped_column(String(16), index=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime | None]
    revoked_at: Mapped[datetime | None]
    last_used_at: Mapped[datetime | None]
    # the key this one replaced when it was rotated (issue 6)
    rotated_from_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("api_keys.id", ondelete="SET NULL"))
    # the first key of its rotation chain (its own id when never rotated): revoking a key
    # revokes every key of its lineage made after it (issue 15)
    lineage_id: Mapped[str | None] = mapped_column(String(36), index=True)

    team: Mapped[Team] = relationship()


class Site(Base):
    __tablename__ = "sites"

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    name: Mapped[str] = mapped_column(String(200))
    crs: Mapped[str] = mapped_column(String(2000))  # as the client gave it
    crs_epsg: Mapped[int | None] = mapped_column(Integer)
    crs_wkt: Mapped[str] = mapped_column(Text)  # normalised by pyproj
    description: Mapped[str | None] = mapped_column(Text)
    # the committed upload that is the site's survey (set when its ``index`` job succeeds): a
    # structure job submitted for the site reads its bounds from that upload's COPC index
    survey_upload_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("uploads.id", ondelete="SET NULL"))
    # an upload whose index job was submitted for the site and has not succeeded (yet): it
    # becomes the survey in the transaction that marks that job succeeded; a failed index
    # leaves it here (and the survey as it was) until it is submitted again
    pending_survey_upload_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("uploads.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class Structure(Base):
    __tablename__ = "structures"

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    site_id: Mapped[str] = mapped_column(String(36), ForeignKey("sites.id", ondelete="CASCADE"),
                                         index=True)
    name: Mapped[str] = mapped_column(String(200))
    footprint: Mapped[dict[str, Any]]
    expected_height_m: Mapped[float | None] = mapped_column(Float)
    notes: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    site: Mapped[Site] = relationship()


class Upload(Base):
    """A file sent in parts to the object store; usable once ``state == 'committed'``."""

    __tablename__ = "uploads"

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    filename: Mapped[str] = mapped_column(String(255))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    part_size: Mapped[int] = mapped_column(BigInteger)
    state: Mapped[str] = mapped_column(String(16), default="created", index=True)
    object_key: Mapped[str] = mapped_column(String(1024))
    multipart_id: Mapped[str | None] = mapped_column(String(1024))  # the store's upload id
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    committed_at: Mapped[datetime | None]
    aborted_at: Mapped[datetime | None]
    # the top-down preview the projector renders at commit (pirqa.topdown): "pending",
    # "ready" or "failed" (None: none asked, e.g. before the commit); its metadata (extent,
    # cloud bounds, size, object key) and, when failed, why
    preview_state: Mapped[str | None] = mapped_column(String(16))
    preview: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    preview_error: Mapped[str | None] = mapped_column(Text)
    preview_sent_at: Mapped[datetime | None]

    parts: Mapped[list[UploadPart]] = relationship(
        back_populates="upload", order_by="UploadPart.n", cascade="all, delete-orphan")

    @property
    def part_count(self) -> int:
        """How many parts the whole file takes."""
        return max(1, -(-self.size_bytes // self.part_size))

    @property
    def parts_received(self) -> list[int]:
        """Numbers of the parts the API has received so far."""
        return [p.n for p in self.parts]


class UploadPart(Base):
    __tablename__ = "upload_parts"

    upload_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("uploads.id", ondelete="CASCADE"), primary_key=True)
    n: Mapped[int] = mapped_column(Integer, primary_key=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    etag: Mapped[str] = mapped_column(String(255))
    sha256: Mapped[str | None] = mapped_column(String(64))
    received_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    upload: Mapped[Upload] = relationship(back_populates="parts")


class ModelVersion(Base):
    """A trained completion model; ``team_id = NULL`` is shared by the whole institution."""

    __tablename__ = "model_versions"

    id: Mapped[str] = _id_column()
    team_id: Mapped[str | None] = _team_fk(nullable=True)
    name: Mapped[str] = mapped_column(String(200))
    parent_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("model_versions.id", ondelete="SET NULL"))
    state: Mapped[str] = mapped_column(String(16), default="candidate", index=True)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    manifest: Mapped[dict[str, Any]] = mapped_column(default=dict)
    checkpoint_key: Mapped[str | None] = mapped_column(String(1024))
    # the training job that made it (no foreign key: jobs already point at model versions)
    job_id: Mapped[str | None] = mapped_column(String(36))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    promoted_at: Mapped[datetime | None]
    retired_at: Mapped[datetime | None]


class Job(Base):
    """One unit of work; PostgreSQL is the source of truth for its state (see pirqa.jobs)."""

    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("team_id", "idempotency_key"),
        Index("ix_jobs_state_heartbeat", "state", "heartbeat_at"),
        Index("ix_jobs_team_created", "team_id", "created_at"),
    )

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    kind: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(16), default="queued")
    stage: Mapped[str | None] = mapped_column(String(64))
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    error: Mapped[str | None] = mapped_column(Text)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    # what the finished job reports beside its artifacts: a completion's model_ref
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    idempotency_key: Mapped[str | None] = mapped_column(String(255))
    structure_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("structures.id", ondelete="SET NULL"), index=True)
    upload_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("uploads.id", ondelete="SET NULL"), index=True)
    model_version_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("model_versions.id", ondelete="SET NULL"))
    task_id: Mapped[str | None] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    enqueued_at: Mapped[datetime | None]
    started_at: Mapped[datetime | None]
    heartbeat_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]

    artifacts: Mapped[list[Artifact]] = relationship(
        back_populates="job", order_by="Artifact.name", cascade="all, delete-orphan")


class Artifact(Base):
    """A file a job produced; unique by (job, name) so that a re-run overwrites it."""

    __tablename__ = "artifacts"
    __table_args__ = (UniqueConstraint("job_id", "name"),)

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    job_id: Mapped[str] = mapped_column(String(36), ForeignKey("jobs.id", ondelete="CASCADE"),
                                        index=True)
    name: Mapped[str] = mapped_column(String(255))
    object_key: Mapped[str] = mapped_column(String(1024))
    content_type: Mapped[str] = mapped_column(String(255))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    job: Mapped[Job] = relationship(back_populates="artifacts")


class AuditEvent(Base):
    """Who did what (issue 6 fills it from every write)."""

    __tablename__ = "audit_events"
    __table_args__ = (Index("ix_audit_events_team_created", "team_id", "created_at"),)

    id: Mapped[str] = _id_column()
    team_id: Mapped[str | None] = _team_fk(nullable=True)
    api_key_id: Mapped[str | None] = mapped_column(
        String(36), ForeignKey("api_keys.id", ondelete="SET NULL"))
    actor: Mapped[str | None] = mapped_column(String(255))  # "cli", "key:<prefix>", "worker"
    action: Mapped[str] = mapped_column(String(64))  # "site.create", "job.submit", "key.revoke"
    target_type: Mapped[str | None] = mapped_column(String(32))
    target_id: Mapped[str | None] = mapped_column(String(36))
    client_addr: Mapped[str | None] = mapped_column(String(64))
    details: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


WEBHOOK_DELIVERY_STATES = ("pending", "delivered", "failed")


class Webhook(Base):
    """A team's URL that gets a signed POST when one of its jobs ends (issue 14).

    ``secret`` signs the bodies (HMAC-SHA256), so it is kept as given: it is the receiver's
    key as much as ours. ``swept_at`` is how far the API has turned finished jobs into
    deliveries for this hook (the outbox's watermark; it survives a restart).
    """

    __tablename__ = "webhooks"

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    url: Mapped[str] = mapped_column(String(2000))
    secret: Mapped[str] = mapped_column(String(255))
    description: Mapped[str | None] = mapped_column(String(500))
    active: Mapped[bool] = mapped_column(default=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    swept_at: Mapped[datetime] = mapped_column(default=utcnow)


class WebhookDelivery(Base):
    """One job end to post to one hook: the outbox row, tried until delivered or given up."""

    __tablename__ = "webhook_deliveries"
    __table_args__ = (
        UniqueConstraint("webhook_id", "job_id", "job_finished_at"),
        Index("ix_webhook_deliveries_state_next", "state", "next_attempt_at"),
        Index("ix_webhook_deliveries_webhook_created", "webhook_id", "created_at"),
    )

    id: Mapped[str] = _id_column()
    team_id: Mapped[str] = _team_fk()
    webhook_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("webhooks.id", ondelete="CASCADE"))
    job_id: Mapped[str] = mapped_column(String(36), ForeignKey("jobs.id", ondelete="CASCADE"),
                                        index=True)
    job_finished_at: Mapped[datetime]
    event: Mapped[str] = mapped_column(String(64))  # "job.succeeded", "job.failed", ...
    payload: Mapped[dict[str, Any]]
    state: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_attempt_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_status: Mapped[int | None] = mapped_column(Integer)
    last_error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    delivered_at: Mapped[datetime | None]
