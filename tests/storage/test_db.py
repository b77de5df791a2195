"""Database URLs and engines: defaults, driver normalisation, clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.settings import DEFAULT_DATABASE_URL, Settings, database_url
from app.storage.engine import Database, DatabaseError, make_engine, resolve_url


def test_url_resolution(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TRACKQA_DATABASE_URL", raising=False)
    assert database_url() == Settings().database_url == DEFAULT_DATABASE_URL
    assert DEFAULT_DATABASE_URL == "sqlite:///./trackqa.db"
    monkeypatch.setenv("TRACKQA_DATABASE_URL", "sqlite:////var/lib/x.db")
    assert database_url() == Settings().database_url == "sqlite:////var/lib/x.db"
    assert database_url("sqlite:///y.db") == "sqlite:///y.db"  # explicit beats the environment
    # The storage layer never reads the environment: the URL always comes from the caller.
    assert resolve_url("sqlite:///y.db") == "sqlite:///y.db"
    with pytest.raises(DatabaseError, match="URL or an engine"):
        Database()
    assert resolve_url("postgresql://u:p@h/db") == "postgresql+psycopg://u:p@h/db"
    assert resolve_url("postgres://u@h:5433/db") == "postgresql+psycopg://u@h:5433/db"
    assert resolve_url("postgresql+psycopg://u@h/db") == "postgresql+psycopg://u@h/db"


def test_bad_urls_are_refused_clearly(tmp_path: Path) -> None:
    with pytest.raises(DatabaseError, match="unsupported database 'mysql'"):
        make_engine("mysql://u@h/db")
    with pytest.raises(DatabaseError, match="invalid database URL"):
        make_engine("not a url")
    with pytest.raises(DatabaseError, match="does not exist"):
        make_engine(f"sqlite:///{tmp_path / 'missing' / 'x.db'}")
