"""A real ``trackqa serve`` process on a free local port, for tests that need one.

Unlike the in-process servers of ``conftest.py``, this is a separate process: its memory
can be measured, and a client that misbehaves at the socket level cannot disturb pytest.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

STARTUP_TIMEOUT_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def trackqa_command() -> list[str]:
    script = Path(sys.executable).with_name("trackqa")
    if script.exists():
        return [str(script)]
    return [
        sys.executable,
        "-c",
        "import sys; from app.cli import main; sys.exit(main(sys.argv[1:]))",
    ]


@dataclass
class ServeProcess:
    base_url: str
    port: int
    proc: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


@contextmanager
def serve(db_url: str, workdir: Path, **env: str) -> Iterator[ServeProcess]:
    """``trackqa serve --db db_url`` with ``TRACKQA_*`` overrides from ``env``; stopped after."""
    port = free_port()
    log_path = workdir / f"serve-{port}.log"
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **env}
    full_env.pop("TRACKQA_DATABASE_URL", None)
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [*trackqa_command(), "serve", "--port", str(port), "--db", db_url],
            cwd=workdir,
            env=full_env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    srv = ServeProcess(f"http://127.0.0.1:{port}", port, proc, log_path)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            try:
                with urllib.request.urlopen(f"{srv.base_url}/api/v1/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"trackqa serve did not start:\n{srv.log()[-4000:]}")
            time.sleep(0.2)
        yield srv
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
