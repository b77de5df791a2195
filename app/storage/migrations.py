"""The schema: Alembic migrations shipped with the package, run from code.

``init_db(url)`` is ``alembic upgrade head`` and registers the built-in protocols and
tolerance profiles; ``trackqa serve`` and ``trackqa db upgrade`` call it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.resources import Asset, MissingAssetError, asset_dir
from app.storage.engine import Database, DatabaseError, make_engine, resolve_url


def migrations_dir() -> Path:
    """The Alembic script directory shipped with the package (:mod:`app.resources`)."""
    try:
        return asset_dir(Asset.MIGRATIONS)
    except MissingAssetError as exc:
        raise DatabaseError(str(exc)) from exc


def alembic_config(url: str) -> Any:
    """An Alembic ``Config`` for ``url`` without needing ``alembic.ini`` on disk."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    # ConfigParser interpolates '%': escape it (URL-encoded passwords contain it).
    cfg.set_main_option("sqlalchemy.url", resolve_url(url).replace("%", "%%"))
    return cfg


def init_db(url: str, *, seed_builtins: bool = True) -> None:
    """Bring the database at ``url`` to the newest schema (``alembic upgrade head``).

    Then, unless ``seed_builtins`` is false, register the built-in protocols and tolerance
    profiles (idempotent), so that listing them needs no special case.
    """
    from alembic import command

    command.upgrade(alembic_config(url), "head")
    if seed_builtins:
        from app.storage.repository import ensure_builtins

        db = Database(url)
        try:
            with db.transaction() as s:
                ensure_builtins(s)
        finally:
            db.dispose()


def downgrade_db(url: str, revision: str = "base") -> None:
    from alembic import command

    command.downgrade(alembic_config(url), revision)


def current_revision(url: str) -> str | None:
    """The Alembic revision the database at ``url`` is at, or ``None`` before any migration."""
    from alembic.runtime.migration import MigrationContext

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()
    finally:
        engine.dispose()
