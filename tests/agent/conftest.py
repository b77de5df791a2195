"""Real processes for the room agent's tests: ``trackqa serve`` on the ``db_url`` database
(SQLite and PostgreSQL), the phantom simulator serving a real TCP socket in this process
(so that a test sees the very moment a STOP reaches the phantom), and ``trackqa agent``
in its own process, driving it over ``socket://`` with a seeded ``sim:`` tracker."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.agent.journal import SessionJournal
from app.api.tokens import issue_agent_token, issue_token
from app.core.data import FrameSet
from app.hardware.phantom.simulator import PhantomSimulator
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import Phantom, QASession, User
from app.storage.rawcodec import decode_frames

REPO = Path(__file__).resolve().parents[2]
TRACKQA = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]
#: Simulated hardware runs this many times faster than real time (phantom and tracker).
SPEED = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def trackqa(*args: str) -> str:
    r = subprocess.run(
        [*TRACKQA, *args], capture_output=True, text=True, timeout=120, cwd=REPO, check=False
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


@dataclass
class Server:
    db_url: str
    port: int
    env: dict[str, str]
    log: Path
    proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(
                [*TRACKQA, "serve", "--port", str(self.port), "--db", self.db_url],
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=REPO,
                env={**os.environ, **self.env},
            )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log.read_text()
            try:
                if httpx.get(f"{self.url}/api/v1/health", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                time.sleep(0.05)
        raise AssertionError("the server did not answer")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def tail(self, n: int = 30) -> str:
        return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()


@dataclass
class Stack:
    """A server, one agent-attached phantom with its simulator, and helpers."""

    server: Server
    tmp: Path
    admin: str
    agent_token: str
    device_id: int
    phantom_id: int
    sim: PhantomSimulator
    sim_url: str
    db: Database
    agents: list[subprocess.Popen[bytes]] = field(default_factory=list)

    @property
    def h(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.admin}"}

    def client(self, token: str | None = None) -> httpx.Client:
        return httpx.Client(
            base_url=self.server.url,
            headers={"Authorization": f"Bearer {token or self.admin}"},
            timeout=30,
        )

    def start_agent(self, *extra: str, state: str = "state") -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"agent-{len(self.agents)}.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(
            [
                *TRACKQA, "agent", "--server", self.server.url, "--token", self.agent_token,
                "--phantom", "room-1", "--port", self.sim_url, "--tracker", "sim:polaris-like",
                "--speed", str(SPEED), "--state-dir", str(self.tmp / state), "--poll", "0.2",
                *extra,
            ],
            stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
            env={**os.environ, "TRACKQA_PHANTOM_HOSTS": "127.0.0.1"},
        )  # fmt: skip
        self.agents.append(proc)
        return proc

    def agent_log(self, k: int = 0) -> str:
        text = (self.tmp / f"agent-{k}.log").read_text(errors="replace")
        return "\n".join(ln for ln in text.splitlines() if "HTTP Request" not in ln)[-3000:]

    def logs(self) -> str:
        return f"agent:\n{self.agent_log()}\nserver:\n{self.server.tail()}"

    def queue(self, protocol: str = "daily-quick") -> int:
        with self.client() as c:
            r = c.post(
                "/api/v1/sessions",
                json={
                    "device_id": self.device_id,
                    "phantom_id": self.phantom_id,
                    "protocol": protocol,
                },
            )
        assert r.status_code == 202, r.text
        assert r.json()["status"] == "queued"
        return int(r.json()["id"])

    def session(self, sid: int) -> dict[str, object]:
        with self.client() as c:
            return c.get(f"/api/v1/sessions/{sid}").json()

    def n_blocks(self, sid: int) -> int:
        with self.db.session() as s:
            return len(repo.get(s, QASession, sid).pose_blocks)

    def wait(self, cond: object, timeout_s: float, what: str, poll_s: float = 0.05) -> float:
        """Wait for ``cond()``; returns the seconds it took."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if cond():  # type: ignore[operator]
                return time.monotonic() - t0
            time.sleep(poll_s)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")

    def server_frames(self, sid: int) -> FrameSet:
        with self.db.session() as s:
            return repo.load_raw(s, sid)[1]

    def journal(self, sid: int, state: str = "state") -> SessionJournal:
        return SessionJournal(self.tmp / state, sid)


def journal_frames(journal: SessionJournal) -> FrameSet:
    import base64

    return FrameSet.concatenate(
        [decode_frames(base64.b64decode(b["frames"])) for b in journal.blocks()]
    )


def assert_bitwise_equal(a: FrameSet, b: FrameSet) -> None:
    assert len(a) == len(b)
    for name in ("t_s", "position_mm", "quat_wxyz", "host_time_s", "device_frame"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert np.array_equal(
                np.ascontiguousarray(x).view(np.uint64), np.ascontiguousarray(y).view(np.uint64)
            ), name
    assert np.array_equal(a.valid, b.valid)


def make_stack(db_url: str, tmp_path: Path, env: dict[str, str] | None = None) -> Iterator[Stack]:
    db = Database(db_url)
    with db.session() as s:  # in-process: a CLI process each would double the set-up time
        boss = User(name="boss", role="admin", active=True)
        s.add(boss)
        s.flush()
        admin, _ = issue_token(s, boss, name="test")
        s.commit()
    server = Server(
        db_url,
        free_port(),
        {
            "TRACKQA_AGENT_HEARTBEAT_S": "0.25",
            "TRACKQA_LEASE_TTL_S": "2",
            "TRACKQA_HEARTBEAT_S": "0.25",
            "TRACKQA_PHANTOM_HOSTS": "127.0.0.1",
            **(env or {}),
        },
        tmp_path / "server.log",
    )
    sim = PhantomSimulator(speed=SPEED, seed=7)
    host, port = sim.serve_tcp("127.0.0.1", 0)
    server.start()
    stack = None
    try:
        h = {"Authorization": f"Bearer {admin}"}
        with httpx.Client(base_url=server.url, headers=h, timeout=30) as c:
            dev = c.post(
                "/api/v1/devices",
                json={"name": "polaris-1", "kind": "ir", "tracker_source": "sim:polaris-like"},
            ).json()
            ph = c.post(
                "/api/v1/phantoms",
                json={"name": "room-1", "port_url": f"socket://{host}:{port}",
                      "attachment": "agent"},
            ).json()  # fmt: skip
        with db.session() as s:
            token, _ = issue_agent_token(s, s.get(Phantom, ph["id"]))
            s.commit()
        stack = Stack(
            server, tmp_path, admin, token, dev["id"], ph["id"], sim,
            f"socket://{host}:{port}", db,
        )  # fmt: skip
        yield stack
    finally:
        for proc in stack.agents if stack else []:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        server.stop()
        sim.close()
        db.dispose()


@pytest.fixture
def stack(db_url: str, tmp_path: Path) -> Iterator[Stack]:
    yield from make_stack(db_url, tmp_path)
