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
    ``app.storage.db.Database(db_url)``, disposed after the test.
``engine`` / ``session``
    ``db.engine`` and a ``Session`` from ``db`` (closed after the test).
``pg_server`` (session scope)
    The throwaway PostgreSQL server (:class:`PostgresServer`), started on first use with
    ``initdb``/``pg_ctl`` in a temp directory on a free port and stopped at the end. As root
    (CI), it runs as the ``postgres`` system user through ``runuser``. Missing binaries
    FAIL the tests that need it, with a message naming the package to install.

To run only one backend: ``pytest -k sqlite`` or ``pytest -k postgresql``.
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings
from sqlalchemy import create_engine, text
from sqlalchemy.orm import Session

from app.storage.db import Database, init_db

# CI explores the same examples on every run, so a red build points at the change, not at
# the draw; locally, each run explores new ones. Property bounds are ~4 sigma either way.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

_TEMPLATE_DB = "trackqa_template"
_counter = itertools.count(1)


def _find_pg_bin() -> Path | None:
    found = shutil.which("pg_ctl")
    if found:
        return Path(found).resolve().parent
    versions = sorted(
        glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
        key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0,
    )
    return Path(versions[-1]).parent if versions else None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PostgresServer:
    """A PostgreSQL cluster in a temp dir, trust auth on 127.0.0.1 only."""

    bindir: Path
    datadir: Path
    port: int
    as_user: str | None  # run the binaries through runuser as this user (when we are root)
    user: str = "postgres"

    def _cmd(self, *args: str) -> list[str]:
        prog = [str(self.bindir / args[0]), *args[1:]]
        return ["runuser", "-u", self.as_user, "--", *prog] if self.as_user else prog

    def run(self, *args: str) -> None:
        proc = subprocess.run(self._cmd(*args), capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            log = self.datadir.parent / "server.log"
            tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
            raise RuntimeError(
                f"{' '.join(args[:2])} failed ({proc.returncode}): {proc.stderr.strip()}\n{tail}"
            )

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}/{database}"

    def admin_execute(self, sql: str) -> None:
        engine = create_engine(self.url(), isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as conn:
                conn.execute(text(sql))
        finally:
            engine.dispose()


def _start_postgres() -> PostgresServer:
    bindir = _find_pg_bin()
    if bindir is None or not (bindir / "initdb").exists():
        pytest.fail(
            "PostgreSQL server binaries (initdb, pg_ctl) are not installed; the PostgreSQL "
            "half of the suite cannot run. Install Debian's 'postgresql' package "
            "(`make postgres-tools` does it as root).",
            pytrace=False,
        )
    as_user: str | None = None
    root = os.geteuid() == 0
    # As root, stay out of a private $TMPDIR that the postgres user could not enter.
    base = Path(tempfile.mkdtemp(prefix="trackqa-pg-", dir="/tmp" if root else None))
    if root:
        # PostgreSQL refuses to run as root: hand the cluster to the postgres system user.
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            pytest.fail(
                "running as root, but there is no 'postgres' system user to run the "
                "throwaway PostgreSQL server as (install Debian's 'postgresql' package)",
                pytrace=False,
            )
        if shutil.which("runuser") is None:
            pytest.fail("running as root, but 'runuser' is missing (util-linux)", pytrace=False)
        os.chown(base, pw.pw_uid, pw.pw_gid)
        as_user = "postgres"
    datadir = base / "data"
    server = PostgresServer(bindir=bindir, datadir=datadir, port=_free_port(), as_user=as_user)
    server.run(
        "initdb", "-D", str(datadir), "-U", "postgres", "--auth=trust", "-E", "UTF8",
        "--no-locale", "--no-sync",
    )  # fmt: skip
    opts = (
        f"-p {server.port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off "
        "-c synchronous_commit=off -c full_page_writes=off -c max_connections=200"
    )
    server.run("pg_ctl", "-D", str(datadir), "-o", opts, "-l", str(base / "server.log"), "-w",
               "-t", "60", "start")  # fmt: skip
    return server


def _stop_postgres(server: PostgresServer) -> None:
    with contextlib.suppress(Exception):
        server.run("pg_ctl", "-D", str(server.datadir), "-m", "immediate", "-w", "stop")
    shutil.rmtree(server.datadir.parent, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PostgresServer]:
    server = _start_postgres()
    try:
        # A migrated template: each test's database is a cheap copy of it.
        server.admin_execute(f"CREATE DATABASE {_TEMPLATE_DB}")
        init_db(server.url(_TEMPLATE_DB))
        yield server
    finally:
        _stop_postgres(server)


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
