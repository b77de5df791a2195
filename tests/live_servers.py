"""Real ``trackqa serve`` processes on one database, for tests (and ``make bench``).

``ServerProcess(db_url, sim_speed=...)`` starts ``trackqa serve`` in its own process on a
free port, waits until ``/health`` answers and stops it with SIGINT (or SIGKILL with
``kill()``). Its output goes to a log file, shown when something fails.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
TRACKQA = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"trackqa serve exited:\n{self.log()}")
            try:
                if httpx.get(f"{self.base_url}/api/v1/health", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise AssertionError(f"trackqa serve did not answer /health:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def stop(self, timeout_s: float = 30.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()
        self.log_path.unlink(missing_ok=True)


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
