"""Real ``trackqa serve`` processes and the system Chromium, for tests and ``make bench``.

One place for what every live-server test needs: a free port, the ``trackqa`` command,
waiting until ``/api/v1/health`` answers, reading a server's output while it runs, and
stopping it (a signal, then SIGKILL when it does not exit).

* ``ServerProcess(db_url, sim_speed=...)`` starts ``trackqa serve`` in its own process,
  its output going to a log file, shown when something fails; stopped with SIGINT (or
  SIGKILL with ``kill()``).
* ``serve(db_url, workdir, **env)`` is the same as a context manager, with ``TRACKQA_*``
  overrides.
* ``demo_server(tmp, ready=...)`` runs ``trackqa serve --demo`` and keeps its printed lines
  (the one-time login URL among them).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

REPO = Path(__file__).resolve().parents[1]
TRACKQA = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]
STARTUP_TIMEOUT_S = 60.0
#: Debian's chromium (``playwright install`` cannot download browsers on closed networks).
CHROMIUM = os.environ.get("TRACKQA_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
LOGIN_URL_RE = re.compile(r"(https?://[^\s]+\?token=[^\s]+)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def trackqa_command() -> list[str]:
    """The installed ``trackqa`` console script, or its entry point run by this Python."""
    script = Path(sys.executable).with_name("trackqa")
    return [str(script)] if script.exists() else list(TRACKQA)


def chromium_missing() -> str | None:
    """Why the system Chromium cannot run, or None."""
    if os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK):
        return None
    return f"{CHROMIUM} is missing: install Debian's 'chromium' package"


def wait_until_healthy(
    base_url: str,
    proc: subprocess.Popen[Any],
    timeout_s: float = STARTUP_TIMEOUT_S,
    log: Callable[[], str] = lambda: "",
) -> None:
    """Return once ``/api/v1/health`` answers 200; fail with the server's ``log()`` if it
    exits or does not answer within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(f"{base_url}/api/v1/health", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        if proc.poll() is not None:
            raise AssertionError(f"trackqa serve exited:\n{log()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"trackqa serve did not answer /api/v1/health:\n{log()}")
        time.sleep(0.05)


def stop_process(
    proc: subprocess.Popen[Any], timeout_s: float = 30.0, sig: int = signal.SIGINT
) -> None:
    """Send ``sig`` (a graceful shutdown); SIGKILL if it has not exited after ``timeout_s``."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def pump_lines(
    proc: subprocess.Popen[str], out: list[str], on_line: Callable[[str], None] | None = None
) -> threading.Thread:
    """Read ``proc``'s text stdout into ``out`` in a daemon thread (so that a chatty server
    never blocks on a full pipe)."""

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            out.append(line)
            if on_line is not None:
                on_line(line)

    t = threading.Thread(target=pump, daemon=True)
    t.start()
    return t


class ServerProcess:
    """One ``trackqa serve`` process (``workers`` uvicorn workers) on ``db_url``."""

    def __init__(
        self,
        db_url: str,
        *,
        sim_speed: float | None = None,
        workers: int = 1,
        env: dict[str, str] | None = None,
    ) -> None:
        self.db_url = db_url
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        extra = {"TRACKQA_SIM_SPEED": repr(float(sim_speed))} if sim_speed is not None else {}
        self._env = {**os.environ, "PYTHONPATH": str(REPO), **extra, **(env or {})}
        self._workers = workers
        fd, name = tempfile.mkstemp(prefix="trackqa-serve-", suffix=".log")
        os.close(fd)
        self.log_path = Path(name)
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 60.0) -> ServerProcess:
        cmd = [*TRACKQA, "serve", "--port", str(self.port), "--db", self.db_url,
               "--log-level", "warning"]  # fmt: skip
        if self._workers > 1:
            cmd += ["--workers", str(self._workers)]
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=self._env
            )
        wait_until_healthy(self.base_url, self.proc, timeout_s, self.log)
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def stop(self, timeout_s: float = 30.0) -> None:
        if self.proc is not None:
            stop_process(self.proc, timeout_s)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
        self.log_path.unlink(missing_ok=True)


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
    """``trackqa serve --db db_url`` with ``TRACKQA_*`` overrides from ``env``; stopped after.

    Unlike the in-process servers of ``conftest.py``, this is a separate process: its memory
    can be measured, and a client that misbehaves at the socket level cannot disturb pytest.
    """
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
        wait_until_healthy(srv.base_url, proc, log=lambda: srv.log()[-4000:])
        yield srv
    finally:
        stop_process(proc, 20, signal.SIGTERM)


@dataclass
class DemoServer:
    """A running ``trackqa serve --demo``: its URLs, and every line it printed so far."""

    base_url: str
    login_url: str
    db_url: str
    tmp: Path
    proc: subprocess.Popen[str]
    output: list[str] = field(default_factory=list)

    @property
    def netloc(self) -> str:
        return urlsplit(self.base_url).netloc

    def log(self) -> str:
        return "".join(self.output[-60:])


@contextmanager
def demo_server(
    tmp: Path,
    *,
    db_name: str = "trackqa.db",
    ready: re.Pattern[str] = LOGIN_URL_RE,
    timeout_s: float = STARTUP_TIMEOUT_S,
    command: list[str] | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[DemoServer]:
    """``trackqa serve --demo`` on a SQLite file in ``tmp``, yielded once a printed line
    matches ``ready`` (by default the login URL) and ``/api/v1/health`` answers.

    ``command`` is another ``trackqa`` (an installed wheel's), ``env`` its whole environment.
    """
    port = free_port()
    db_url = f"sqlite:///{tmp / db_name}"
    if env is None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("TRACKQA_DATABASE_URL", None)
    proc = subprocess.Popen(
        [*(command or trackqa_command()), "serve", "--demo", "--port", str(port), "--db", db_url],
        cwd=tmp,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    srv = DemoServer(f"http://127.0.0.1:{port}", "", db_url, tmp, proc)
    found = threading.Event()

    def on_line(line: str) -> None:
        m = LOGIN_URL_RE.search(line)
        if m and not srv.login_url:
            srv.login_url = m.group(1)
        if ready.search(line):
            found.set()

    pump_lines(proc, srv.output, on_line)
    try:
        deadline = time.monotonic() + timeout_s
        while not found.wait(0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(
                    f"trackqa serve --demo printed no line matching {ready.pattern!r}; "
                    f"its output:\n{srv.log()}"
                )
        wait_until_healthy(srv.base_url, proc, max(deadline - time.monotonic(), 5.0), srv.log)
        yield srv
    finally:
        stop_process(proc, 15, signal.SIGTERM)


def parse_sse(lines: Any) -> Any:
    """``(event, data)`` pairs from an iterator of SSE text lines."""
    import json

    event, data = "message", []
    for line in lines:
        if line == "":
            if data:
                yield event, json.loads("\n".join(data))
            event, data = "message", []
        elif line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


_WATCH = """
import json, sys, time, httpx
base, period_s = sys.argv[1], float(sys.argv[2])
out = []
with httpx.Client(base_url=base, timeout=30) as c:
    print("ready", flush=True)
    while True:
        t0 = time.perf_counter()
        r = c.get("/api/v1/health")
        out.append((time.perf_counter() - t0, r.status_code))
        import select
        if select.select([sys.stdin], [], [], period_s)[0]:
            break
print(json.dumps(out), flush=True)
"""


class HealthWatcher:
    """Polls ``/health`` from a process of its own (so that the test's own load does not
    slow the measuring client) every ``period_s``; ``stop()`` returns ``(seconds, status)``
    pairs."""

    def __init__(self, base_url: str, period_s: float = 0.1) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _WATCH, base_url, str(period_s)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "ready"

    def stop(self) -> list[tuple[float, int]]:
        import json

        out, _ = self.proc.communicate("stop\n", timeout=60)
        return [(float(s), int(code)) for s, code in json.loads(out.strip().splitlines()[-1])]
