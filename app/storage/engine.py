"""Engines and sessions for SQLite (default) and PostgreSQL.

Usage::

    from app.storage.engine import Database
    from app.storage.migrations import init_db

    init_db(url)                    # alembic upgrade head; what ``trackqa serve`` does
    db = Database(url)              # engine + sessionmaker
    with db.transaction() as s:     # commits on success, rolls back on error
        s.add(...)
    with db.session() as s:         # plain session, you commit
        ...
    db.dispose()

The URL always comes from the caller: the configuration (``TRACKQA_DATABASE_URL`` and its
default) is read in one place, :class:`app.settings.Settings`. Every session of a
:class:`Database` carries the record rules of :mod:`app.storage.hooks`; the JSON columns
are read by :mod:`app.storage.jsoncodec`; the schema is :mod:`app.storage.migrations`'.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import CursorResult, make_url
from sqlalchemy.orm import Session, sessionmaker

from app.storage.hooks import install_hooks
from app.storage.jsoncodec import safe_json_loads

#: How long a SQLite writer waits for another one before giving up (the worker and the API
#: write from different threads).
SQLITE_BUSY_TIMEOUT_MS = 30_000
#: Largest part of a SQLite file read through a memory map (address space, not memory).
SQLITE_MMAP_BYTES = 1 << 30


class DatabaseError(RuntimeError):
    """A database URL or schema problem the user can fix."""


def resolve_url(url: str) -> str:
    """``url`` with its driver made explicit: ``postgresql://`` and ``postgres://`` are
    taken to mean the psycopg 3 driver, the one installed."""
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def _lenient_text(raw: bytes) -> str:
    # SQLite stores whatever bytes it is given as TEXT; bad UTF-8 reads as U+FFFD, not a 500.
    return raw.decode("utf-8", "replace")


def _sqlite_on_connect(dbapi_conn: Any, _record: Any) -> None:
    dbapi_conn.text_factory = _lenient_text
    cur = dbapi_conn.cursor()
    try:
        cur.execute("PRAGMA foreign_keys=ON")
        # A REPLACE that deletes a row fires its DELETE triggers (records are append-only);
        # the schema's insert checks refuse REPLACE on connections without this too.
        cur.execute("PRAGMA recursive_triggers=ON")
        cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        # WAL lets the API read while the worker writes; not available for :memory:.
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        # Read pages through a memory map, shared by every connection and process: a
        # year-long trend walks ~8 MB of result rows, four times the default page cache.
        cur.execute(f"PRAGMA mmap_size={SQLITE_MMAP_BYTES}")
    finally:
        cur.close()


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine for ``url`` (see :func:`resolve_url`), with SQLite set up for threads and WAL."""
    url = resolve_url(url)
    try:
        parsed = make_url(url)
    except Exception as exc:  # sqlalchemy.exc.ArgumentError and friends
        raise DatabaseError(f"invalid database URL {url!r}: {exc}") from None
    backend = parsed.get_backend_name()
    kwargs.setdefault("json_deserializer", safe_json_loads)
    if backend == "sqlite":
        kwargs.setdefault("connect_args", {})
        kwargs["connect_args"].setdefault("check_same_thread", False)
        kwargs["connect_args"].setdefault("timeout", SQLITE_BUSY_TIMEOUT_MS / 1000)
        database = parsed.database
        if database and database != ":memory:":
            parent = Path(database).expanduser().resolve().parent
            if not parent.is_dir():
                raise DatabaseError(f"database directory {parent} does not exist")
        engine = create_engine(parsed, **kwargs)
        event.listen(engine, "connect", _sqlite_on_connect)
        return engine
    if backend == "postgresql":
        kwargs.setdefault("pool_pre_ping", True)
        return create_engine(parsed, **kwargs)
    raise DatabaseError(f"unsupported database {backend!r} in {url!r}; use sqlite or postgresql")


def _pool_options(
    url: str, size: int | None, overflow: int | None, timeout_s: float | None
) -> dict[str, Any]:
    """Queue-pool sizes, for the engines that have a queue pool (not in-memory SQLite)."""
    parsed = make_url(resolve_url(url))
    if parsed.get_backend_name() == "sqlite" and parsed.database in (None, "", ":memory:"):
        return {}
    opts: dict[str, Any] = {}
    if size is not None:
        opts["pool_size"] = size
    if overflow is not None:
        opts["max_overflow"] = overflow
    if timeout_s is not None:
        opts["pool_timeout"] = timeout_s
    return opts


class Database:
    """An engine and its sessionmaker; the handle every repository, job and route receives."""

    def __init__(
        self,
        url: str | None = None,
        *,
        engine: Engine | None = None,
        pool_size: int | None = None,
        max_overflow: int | None = None,
        pool_timeout_s: float | None = None,
    ) -> None:
        if engine is None:
            if url is None:
                raise DatabaseError("a database URL or an engine is needed")
            engine = make_engine(url, **_pool_options(url, pool_size, max_overflow, pool_timeout_s))
        self.engine = engine
        self.url = self.engine.url.render_as_string(hide_password=False)
        self.sessionmaker: sessionmaker[Session] = sessionmaker(self.engine, expire_on_commit=False)
        install_hooks(self.sessionmaker)

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    def session(self) -> Session:
        return self.sessionmaker()

    @contextmanager
    def transaction(self) -> Iterator[Session]:
        """A session in a transaction: committed on success, rolled back on an exception."""
        with self.sessionmaker.begin() as s:
            yield s

    def reachable(self) -> bool:
        """Whether the database answers a trivial query now (a health probe: never raises)."""
        try:
            with self.session() as s:
                s.execute(text("SELECT 1"))
        except Exception:  # reported, not raised: a probe answers even when the DB is down
            return False
        return True

    def dispose(self) -> None:
        self.engine.dispose()

    def __repr__(self) -> str:
        return f"Database({self.engine.url.render_as_string(hide_password=True)!r})"


def affected_rows(result: object) -> int:
    """The rows a DML statement matched. ``Session.execute`` gives DML a ``CursorResult``,
    which SQLAlchemy 2.0 and 2.1 type differently; this holds on both."""
    if not isinstance(result, CursorResult):
        raise TypeError(f"not the result of a DML statement: {type(result).__name__}")
    return int(result.rowcount)
