"""A throwaway PostgreSQL server for the tests and the benchmarks.

``start_postgres()`` runs ``initdb`` and ``pg_ctl start`` in a temp directory, on a free
port, with trust authentication on 127.0.0.1 only and durability turned off (the data is
thrown away). As root (CI), PostgreSQL refuses to run as root, so the cluster is handed to
the ``postgres`` system user and its binaries run through ``runuser``. ``stop_postgres()``
stops it and removes the directory.

Missing binaries raise :class:`PostgresUnavailableError` with a message naming the package to
install; the test fixture turns that into a failure, never a skip.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import create_engine, text


class PostgresUnavailableError(RuntimeError):
    """The server cannot be started here; the message says what to install."""


def find_pg_bin() -> Path | None:
    found = shutil.which("pg_ctl")
    if found:
        return Path(found).resolve().parent
    versions = sorted(
        glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
        key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0,
    )
    return Path(versions[-1]).parent if versions else None


def free_port() -> int:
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


def start_postgres(max_connections: int = 200) -> PostgresServer:
    bindir = find_pg_bin()
    if bindir is None or not (bindir / "initdb").exists():
        raise PostgresUnavailableError(
            "PostgreSQL server binaries (initdb, pg_ctl) are not installed; the PostgreSQL "
            "half of the suite cannot run. Install Debian's 'postgresql' package "
            "(`make postgres-tools` does it as root)."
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
            raise PostgresUnavailableError(
                "running as root, but there is no 'postgres' system user to run the "
                "throwaway PostgreSQL server as (install Debian's 'postgresql' package)"
            ) from None
        if shutil.which("runuser") is None:
            raise PostgresUnavailableError("running as root, but 'runuser' is missing (util-linux)")
        os.chown(base, pw.pw_uid, pw.pw_gid)
        as_user = "postgres"
    datadir = base / "data"
    server = PostgresServer(bindir=bindir, datadir=datadir, port=free_port(), as_user=as_user)
    server.run(
        "initdb", "-D", str(datadir), "-U", "postgres", "--auth=trust", "-E", "UTF8",
        "--no-locale", "--no-sync",
    )  # fmt: skip
    opts = (
        f"-p {server.port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off "
        f"-c synchronous_commit=off -c full_page_writes=off -c max_connections={max_connections}"
    )
    server.run("pg_ctl", "-D", str(datadir), "-o", opts, "-l", str(base / "server.log"), "-w",
               "-t", "60", "start")  # fmt: skip
    return server


def stop_postgres(server: PostgresServer) -> None:
    with contextlib.suppress(Exception):
        server.run("pg_ctl", "-D", str(server.datadir), "-m", "immediate", "-w", "stop")
    shutil.rmtree(server.datadir.parent, ignore_errors=True)
