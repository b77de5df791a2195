"""``trackqa db``: the database schema, with the migrations shipped in the package.

An installed wheel has no ``alembic.ini`` and no checkout to run ``alembic`` in: these
commands run Alembic on the package's own migrations (:mod:`app.resources`), so that a
deployment migrates first and then serves (``trackqa db upgrade && trackqa serve``).
"""

from __future__ import annotations

import argparse
from typing import Any

from app.cli import CliError, db_option


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("db", help="database schema: migrate, show the history")
    sub = p.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    up = sub.add_parser(
        "upgrade",
        help="apply every migration not yet applied, and register the built-in protocols",
    )
    db_option(up)
    up.set_defaults(func=_upgrade)
    hist = sub.add_parser("history", help="list the shipped migrations, oldest first")
    hist.set_defaults(func=_history)
    cur = sub.add_parser("current", help="the revision the database is at")
    db_option(cur)
    cur.set_defaults(func=_current)


def shipped_revisions() -> list[tuple[str, str]]:
    """``(revision, description)`` of every migration the package ships, oldest first."""
    from alembic.script import ScriptDirectory

    from app.storage.migrations import migrations_dir

    script = ScriptDirectory(str(migrations_dir()))
    revisions = list(script.walk_revisions("base", "heads"))
    return [(r.revision, (r.doc or "").strip().split("\n")[0]) for r in reversed(revisions)]


def _url(args: argparse.Namespace) -> str:
    from app.settings import database_url
    from app.storage.engine import resolve_url

    return resolve_url(database_url(getattr(args, "db", None)))


def _upgrade(args: argparse.Namespace) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from app.storage.engine import DatabaseError
    from app.storage.migrations import init_db

    url = _url(args)
    try:
        init_db(url)
    except DatabaseError as exc:
        raise CliError(str(exc)) from None
    except (SQLAlchemyError, OSError) as exc:
        raise CliError(f"cannot migrate the database: {str(exc).splitlines()[0]}") from None
    head = shipped_revisions()[-1][0]
    print(f"trackqa db: the database is at revision {head} (the newest shipped)")
    return 0


def _history(_args: argparse.Namespace) -> int:
    for revision, doc in shipped_revisions():
        print(f"{revision}  {doc}")
    return 0


def _current(args: argparse.Namespace) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from app.storage.engine import DatabaseError
    from app.storage.migrations import current_revision

    try:
        revision = current_revision(_url(args))
    except DatabaseError as exc:
        raise CliError(str(exc)) from None
    except (SQLAlchemyError, OSError) as exc:
        raise CliError(f"cannot read the database: {str(exc).splitlines()[0]}") from None
    head = shipped_revisions()[-1][0]
    if revision is None:
        print("trackqa db: the database has no schema yet (run `trackqa db upgrade`)")
        return 1
    state = "the newest shipped" if revision == head else f"behind {head}: run `trackqa db upgrade`"
    print(f"{revision}  ({state})")
    return 0 if revision == head else 1
