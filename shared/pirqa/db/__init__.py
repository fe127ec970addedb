"""Pirqa's database: models, engines, sessions and migrations.

>>> engine = make_engine(settings.database_url)
>>> init_db(settings.database_url)            # alembic upgrade head
>>> with session_scope(engine) as session: ...
"""

from __future__ import annotations

from pathlib import Path

from pirqa.db.models import (
    JOB_FINISHED,
    JOB_STATES,
    MODEL_STATES,
    ROLES,
    UPLOAD_STATES,
    WEBHOOK_DELIVERY_STATES,
    ApiKey,
    Artifact,
    AuditEvent,
    Base,
    Job,
    ModelVersion,
    Site,
    Structure,
    Team,
    Upload,
    UploadPart,
    Webhook,
    WebhookDelivery,
    new_id,
    utcnow,
)
from pirqa.db.session import make_engine, make_sessionmaker, session_scope
from pirqa.params import JOB_KINDS

MIGRATIONS_DIR = Path(__file__).with_name("migrations")

__all__ = [
    "JOB_FINISHED", "JOB_KINDS", "JOB_STATES", "MODEL_STATES", "ROLES", "UPLOAD_STATES",
    "WEBHOOK_DELIVERY_STATES", "ApiKey", "Artifact", "AuditEvent", "Base", "Job",
    "ModelVersion", "Site", "Structure", "Team", "Upload", "UploadPart", "Webhook",
    "WebhookDelivery", "alembic_config", "init_db", "make_engine", "make_sessionmaker",
    "new_id", "session_scope", "utcnow",
]


def alembic_config(url: str):  # -> alembic.config.Config
    """Return an Alembic configuration for the database at ``url``."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    # '%' would be read as interpolation by configparser
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def init_db(url: str) -> None:
    """Bring the database at ``url`` to the newest schema (``alembic upgrade head``)."""
    from alembic import command

    command.upgrade(alembic_config(url), "head")
