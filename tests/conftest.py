"""Shared database fixtures: every DB-backed test runs on SQLite and on a real PostgreSQL.

Fixtures
--------
``db_url`` (function scope, parametrised ``[sqlite]`` / ``[postgresql]``)
    A SQLAlchemy URL of a fresh database, already migrated to ``alembic upgrade head``,
    private to the test. SQLite: a file in the test's ``tmp_path``. PostgreSQL: a new
    database (copied from a migrated template, so it is cheap) on a throwaway server, dropped
    after the test. Pass it to ``Database(db_url)``, ``create_app(Settings(database_url=...))``
    or a CLI's ``--db``. ``init_db(db_url)`` on it is a no-op.
``empty_db_url``
    The same, but with no tables at all (for migration tests).
``db``
    ``app.storage.engine.Database(db_url)``, disposed after the test.
``engine`` / ``session``
    ``db.engine`` and a ``Session`` from ``db`` (closed after the test).
``pg_server`` (session scope)
    The throwaway PostgreSQL server (:class:`tests.pgserver.PostgresServer`), started on
    first use with ``initdb``/``pg_ctl`` in a temp directory on a free port and stopped at
    the end. As root (CI), it runs as the ``postgres`` system user through ``runuser``.
    Missing binaries FAIL the tests that need it, with a message naming the package to
    install. ``tests/pgserver.py`` is importable on its own: the benchmarks use it too.

To run only one backend: ``pytest -k sqlite`` or ``pytest -k postgresql``.
"""

from __future__ import annotations

import itertools
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings
from sqlalchemy.orm import Session

from app.storage.engine import Database
from app.storage.migrations import init_db
from tests.pgserver import PostgresServer, PostgresUnavailableError, start_postgres, stop_postgres

# CI explores the same examples on every run, so a red build points at the change, not at
# the draw; locally, each run explores new ones. Property bounds are ~4 sigma either way.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def pytest_configure(config: pytest.Config) -> None:
    # A deprecated use of starlette (plain httpx in its TestClient) fails the test. The
    # warning class exists from starlette 1.0; the lowest allowed starlette has none.
    import starlette.exceptions

    if hasattr(starlette.exceptions, "StarletteDeprecationWarning"):
        config.addinivalue_line(
            "filterwarnings", "error::starlette.exceptions.StarletteDeprecationWarning"
        )


_TEMPLATE_DB = "trackqa_template"
_counter = itertools.count(1)


def _start_postgres() -> PostgresServer:
    try:
        return start_postgres()
    except PostgresUnavailableError as exc:
        pytest.fail(str(exc), pytrace=False)


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    server = _start_postgres()
    try:
        # A migrated template: each test's database is a cheap copy of it.
        server.admin_execute(f"CREATE DATABASE {_TEMPLATE_DB}")
        init_db(server.url(_TEMPLATE_DB))
        yield server
    finally:
        stop_postgres(server)


@pytest.fixture(scope="session")
def _sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sqlite-template") / "template.db"
    init_db(f"sqlite:///{path}")
    return path


def _new_database(request: pytest.FixtureRequest, tmp_path: Path, migrated: bool) -> Iterator[str]:
    backend: str = request.param
    if backend == "sqlite":
        path = tmp_path / "trackqa.db"
        if migrated:
            template: Path = request.getfixturevalue("_sqlite_template")
            for suffix in ("", "-wal", "-shm"):
                src = Path(str(template) + suffix)
                if src.exists():
                    shutil.copyfile(src, str(path) + suffix)
        yield f"sqlite:///{path}"
        return
    server: PostgresServer = request.getfixturevalue("pg_server")
    name = f"trackqa_test_{os.getpid()}_{next(_counter)}"
    template_clause = f" TEMPLATE {_TEMPLATE_DB}" if migrated else ""
    server.admin_execute(f"CREATE DATABASE {name}{template_clause}")
    try:
        yield server.url(name)
    finally:
        server.admin_execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


_BACKENDS = ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]


@pytest.fixture(params=_BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    yield from _new_database(request, tmp_path, migrated=True)


@pytest.fixture(params=_BACKENDS)
def empty_db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    yield from _new_database(request, tmp_path, migrated=False)


@pytest.fixture
def db(db_url: str) -> Iterator[Database]:
    database = Database(db_url)
    try:
        yield database
    finally:
        database.dispose()


@pytest.fixture
def engine(db: Database):  # type: ignore[no-untyped-def]
    return db.engine


@pytest.fixture
def session(db: Database) -> Iterator[Session]:
    s = db.session()
    try:
        yield s
    finally:
        s.close()
