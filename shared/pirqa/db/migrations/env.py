"""Alembic environment: the URL comes from the caller (pirqa.db.init_db) or the settings."""

from __future__ import annotations

from alembic import context

from pirqa.db.models import Base
from pirqa.db.session import make_engine

config = context.config
url: str = config.get_main_option("sqlalchemy.url") or ""
if not url:
    from pirqa.config import get_settings

    url = get_settings().database_url


def run_migrations_offline() -> None:
    context.configure(url=url, target_metadata=Base.metadata, literal_binds=True,
                      render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(url)
    with engine.connect() as connection:
        # batch mode lets later migrations alter tables on SQLite too
        context.configure(connection=connection, target_metadata=Base.metadata,
                          render_as_batch=True, compare_type=True)
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
