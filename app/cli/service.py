"""``trackqa serve``, ``trackqa user`` and ``trackqa token``: run the service, manage access."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from app.cli import CliError, db_option
from app.storage.vocab import Role


def register(subparsers: Any) -> None:
    serve = subparsers.add_parser(
        "serve",
        help="run the QA service (REST API and dashboard)",
        description=(
            "Apply the database migrations and serve the REST API under /api/v1 and the "
            "dashboard at /. While no admin has logged in yet, prints a one-time login URL."
        ),
    )
    serve.add_argument("--host", help="address to bind (default 127.0.0.1, TRACKQA_HOST)")
    serve.add_argument("--port", type=int, help="port (default 8000, TRACKQA_PORT; 0 = any)")
    db_option(serve)
    serve.add_argument(
        "--demo",
        action="store_true",
        default=None,
        help="seed simulated devices and ~60 days of history; run sessions at high speed",
    )
    serve.add_argument(
        "--workers",
        type=int,
        help="uvicorn worker processes (default 1, TRACKQA_WORKERS); sessions run in whichever "
        "process holds the phantom's lease",
    )
    serve.add_argument(
        "--log-level", default="info", choices=("critical", "error", "warning", "info", "debug")
    )
    serve.set_defaults(func=_serve)

    user = subparsers.add_parser("user", help="manage users")
    user_sub = user.add_subparsers(dest="user_command", metavar="ACTION", required=True)
    add = user_sub.add_parser("add", help="add a user; prints its API token on the last line")
    add.add_argument("name")
    add.add_argument("--role", required=True, choices=list(Role))
    add.add_argument("--token-name", default="cli", help="label of the first token")
    db_option(add)
    add.set_defaults(func=_user_add)
    pw = user_sub.add_parser(
        "set-password",
        help="set a user's sign-in password (asked twice, or one line from --stdin)",
    )
    pw.add_argument("name")
    pw.add_argument("--stdin", action="store_true", help="read the password from standard input")
    pw.add_argument("--clear", action="store_true", help="remove the password (tokens only)")
    db_option(pw)
    pw.set_defaults(func=_user_set_password)
    lst = user_sub.add_parser("list", help="list users and their live tokens")
    db_option(lst)
    lst.set_defaults(func=_user_list)

    token = subparsers.add_parser("token", help="manage API tokens")
    token_sub = token.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    issue = token_sub.add_parser("issue", help="issue another token to a user")
    issue.add_argument("name", nargs="?", help="user name (not with --agent)")
    issue.add_argument("--token-name", default="cli")
    issue.add_argument(
        "--agent", action="store_true", help="a room agent's token, scoped to --phantom"
    )
    issue.add_argument("--phantom", metavar="NAME", help="the agent's phantom (with --agent)")
    db_option(issue)
    issue.set_defaults(func=_token_issue)
    revoke = token_sub.add_parser("revoke", help="revoke a token by id or by its prefix")
    revoke.add_argument("token", help="token id (from `user list`) or the token's first characters")
    db_option(revoke)
    revoke.set_defaults(func=_token_revoke)


def _settings(args: argparse.Namespace, **extra: Any) -> Any:
    from pydantic import ValidationError

    from app.settings import Settings

    overrides: dict[str, Any] = {k: v for k, v in extra.items() if v is not None}
    if getattr(args, "db", None):
        overrides["database_url"] = args.db
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise CliError(f"invalid setting {where}: {first.get('msg')}") from None


@contextmanager
def _database(url: str) -> Iterator[Any]:
    """The migrated database at ``url``, with database errors turned into one-line errors."""
    from sqlalchemy.exc import SQLAlchemyError

    from app.storage.engine import Database, DatabaseError
    from app.storage.migrations import init_db

    try:
        init_db(url)
        db = Database(url)
    except DatabaseError as exc:
        raise CliError(str(exc)) from None
    except (SQLAlchemyError, OSError) as exc:
        raise CliError(f"cannot open the database {_safe(url)}: {_first_line(exc)}") from None
    try:
        yield db
    except SQLAlchemyError as exc:
        raise CliError(f"database error: {_first_line(exc)}") from None
    finally:
        db.dispose()


def _safe(url: str) -> str:
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return "(unparsable URL)"


def _first_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc
    return (str(orig).strip().splitlines() or [type(orig).__name__])[0]


def _uvicorn_config(settings: Any, args: argparse.Namespace, workers: int) -> Any:
    """uvicorn's own config; several workers import the app factory in each process."""
    import uvicorn

    from app.api import create_app

    common: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "log_level": args.log_level,
        "lifespan": "on",
        "proxy_headers": False,
        "access_log": False,
        # Open event streams would otherwise hold a Ctrl-C until their session ends.
        "timeout_graceful_shutdown": 5,
    }
    if workers == 1:
        return uvicorn.Config(create_app(settings), **common)
    return uvicorn.Config("app.api:create_app", factory=True, workers=workers, **common)


def _bind(config: Any) -> socket.socket:
    """uvicorn's own socket set-up (TCP, so accepted connections get TCP_NODELAY)."""
    try:
        return config.bind_socket()
    except SystemExit:  # uvicorn logs the reason and exits; say it the CLI's way
        raise CliError(f"cannot listen on {config.host}:{config.port}") from None


def _export(settings: Any) -> None:
    """Hand the resolved settings to worker processes, which read them from the
    environment (``Settings()`` in ``create_app``)."""
    values = {
        "DATABASE_URL": settings.database_url,
        "HOST": settings.host,
        "PORT": str(settings.port),
        "DEMO": "true" if settings.demo else "false",
    }
    if settings.sim_speed is not None:
        values["SIM_SPEED"] = repr(float(settings.sim_speed))
    for key, value in values.items():
        os.environ[f"TRACKQA_{key}"] = value


def _serve(args: argparse.Namespace) -> int:
    import uvicorn
    from uvicorn.supervisors import Multiprocess

    from app.api.tokens import bootstrap_login

    settings = _settings(args, host=args.host, port=args.port, demo=args.demo)
    workers = args.workers if args.workers is not None else settings.workers
    if workers < 1:
        raise CliError("--workers must be at least 1")
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    # Bind first: a busy port must not cost the user the login URL printed last time.
    probe = _uvicorn_config(settings, args, 2) if workers > 1 else None
    sock = _bind(probe or uvicorn.Config(app=None, host=settings.host, port=settings.port))  # type: ignore[arg-type]  # only binds
    try:
        with _database(settings.database_url) as db:
            with db.session() as s:
                secret = bootstrap_login(s)
            if workers > 1 and settings.demo:
                # Seed once here rather than racing in every worker.
                from app.jobs.demo import seed_demo

                seed_demo(db)
    except BaseException:
        sock.close()
        raise
    settings = settings.model_copy(update={"port": sock.getsockname()[1]})
    url = settings.public_url()
    mode = "demo service" if settings.demo else "service"
    many = f", {workers} workers" if workers > 1 else ""
    print(f"trackqa {mode} on {url} (database {_safe(settings.database_url)}{many})", flush=True)
    if secret is not None:
        print("Open this URL to log in as admin (one-time link):", flush=True)
        print(f"    {url}/?token={secret}", flush=True)
    else:
        print(
            "An admin has logged in before: log in with your API token, or make one with "
            "`trackqa user add NAME --role R`.",
            flush=True,
        )
    if workers > 1:
        _export(settings)
        os.environ["TRACKQA_DEMO_SEED"] = "false"
    config = _uvicorn_config(settings, args, workers)
    # uvicorn shuts down gracefully on SIGINT/SIGTERM, then re-raises the signal: make both
    # an ordinary exit with status 0 (Ctrl-C, `docker stop`).
    previous = signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        if workers == 1:
            uvicorn.Server(config).run(sockets=[sock])
        else:
            Multiprocess(config, sockets=[sock]).run()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        sock.close()
    return 0


def _exit_on_signal(signum: int, _frame: Any) -> None:
    raise SystemExit(0)


def _with_db(args: argparse.Namespace, fn: Callable[[Any], int]) -> int:
    settings = _settings(args)
    with _database(settings.database_url) as db, db.session() as s:
        return fn(s)


def _user_add(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.api.tokens import issue_token
    from app.storage.audit import audit
    from app.storage.models import User

    name = args.name.strip()
    if not name or len(name) > 100 or any(ord(c) < 32 for c in name):
        raise CliError("user name must be 1 to 100 printable characters")

    def run(s: Any) -> int:
        if s.scalars(select(User).where(User.name == name)).first() is not None:
            raise CliError(f"user {name!r} already exists; use `trackqa token issue {name}`")
        user = User(name=name, role=args.role, active=True)
        s.add(user)
        s.flush()
        secret, tok = issue_token(s, user, kind="api", name=args.token_name)
        audit(
            s,
            "user.create",
            "user",
            user.id,
            detail={"name": name, "role": args.role, "via": "cli"},
        )
        audit(s, "token.issue", "token", tok.id, detail={"user": name, "kind": "api", "via": "cli"})
        s.commit()
        print(f"created {args.role} {name!r} (id {user.id}); API token:", file=sys.stderr)
        print(secret, flush=True)
        return 0

    return _with_db(args, run)


def _read_password(args: argparse.Namespace) -> str | None:
    if args.clear:
        return None
    if args.stdin:
        return sys.stdin.readline().rstrip("\r\n")
    import getpass

    first = getpass.getpass("New password: ")
    if getpass.getpass("Again: ") != first:
        raise CliError("the two passwords differ")
    return first


def _user_set_password(args: argparse.Namespace) -> int:
    from app.storage import repository as repo
    from app.storage import users as store

    password = _read_password(args)

    def run(s: Any) -> int:
        user = store.find_user(s, args.name)
        if user is None:
            raise CliError(f"no user named {args.name!r}")
        try:
            store.set_password(s, user, password, by_id=None)
        except repo.InvalidError as exc:
            raise CliError(str(exc)) from None
        store.revoke_cookies(s, user)
        s.commit()
        done = "removed the password of" if password is None else "set the password of"
        print(f"{done} {user.name!r}; their browser sessions have ended", file=sys.stderr)
        return 0

    return _with_db(args, run)


def _token_issue(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.api.tokens import issue_token
    from app.storage.audit import audit
    from app.storage.models import User

    if args.agent or args.phantom:
        from app.cli.agent import issue_agent_token_cli

        return _with_db(args, lambda s: issue_agent_token_cli(s, args))
    if not args.name:
        raise CliError("give the user name, or --agent --phantom NAME")

    def run(s: Any) -> int:
        user = s.scalars(select(User).where(User.name == args.name)).first()
        if user is None:
            raise CliError(f"no user named {args.name!r}")
        secret, tok = issue_token(s, user, kind="api", name=args.token_name)
        audit(
            s,
            "token.issue",
            "token",
            tok.id,
            detail={"user": user.name, "kind": "api", "via": "cli"},
        )
        s.commit()
        print(secret, flush=True)
        return 0

    return _with_db(args, run)


def _user_list(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.storage.models import ApiToken, User

    def run(s: Any) -> int:
        users = s.scalars(select(User).order_by(User.name)).all()
        print(f"{'id':>4}  {'name':<24} {'role':<10} {'active':<6} tokens (id:prefix)")
        for u in users:
            toks = s.scalars(
                select(ApiToken)
                .where(ApiToken.user_id == u.id, ApiToken.kind == "api")
                .where(ApiToken.revoked_at.is_(None))
                .order_by(ApiToken.id)
            ).all()
            listed = ", ".join(f"{t.id}:{t.prefix}…" for t in toks) or "-"
            print(f"{u.id:>4}  {u.name:<24} {u.role:<10} {'yes' if u.active else 'no':<6} {listed}")
        return 0

    return _with_db(args, run)


def _token_revoke(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.storage.audit import audit
    from app.storage.models import ApiToken, utcnow

    def run(s: Any) -> int:
        ref = args.token.strip()
        if ref.isdigit():
            found = [t for t in [s.get(ApiToken, int(ref))] if t is not None]
        else:
            if len(ref) < 8:
                raise CliError("give a token id or at least its first 8 characters")
            found = s.scalars(select(ApiToken).where(ApiToken.prefix.startswith(ref[:12]))).all()
            found = [t for t in found if (t.prefix.startswith(ref) or ref.startswith(t.prefix))]
        if not found:
            raise CliError(f"no token matches {ref!r}")
        if len(found) > 1:
            raise CliError(f"{len(found)} tokens match {ref!r}; give its id instead")
        tok = found[0]
        if tok.revoked_at is not None:
            print(f"token {tok.id} was already revoked")
            return 0
        tok.revoked_at = utcnow()
        audit(s, "token.revoke", "token", tok.id, detail={"user_id": tok.user_id, "via": "cli"})
        s.commit()
        print(f"revoked token {tok.id} ({tok.prefix}…) of user {tok.user.name!r}")
        return 0

    return _with_db(args, run)
