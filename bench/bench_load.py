"""Load benchmark: real server processes, real HTTP, many clients, one live session.

For SQLite and PostgreSQL, with 1 and with 4 uvicorn workers, it measures req/s and the
p50/p95/p99 latency of

* ``GET /devices`` (the device list),
* ``GET /sessions/{id}/result`` (a full ``paper-2016`` result document, about 130 kB),
* ``GET /devices/{id}/trends`` over one year (about 365 points),

at 1, 10 and 50 concurrent clients, each client on its own kept-alive HTTP/1.1 connection,
while one live session (``daily-quick`` on the simulated phantom and tracker, started with
``POST /sessions``) records. ``GET /health`` at the same concurrency is the baseline each
row is compared with (``×health`` is the p95 ratio). After the load the live session must
be ``completed`` and its frames (the simulated tracker numbers them) gap-free.

The database holds 20 devices × 1 year of daily sessions with complete ``daily-quick``
result documents (``bench_service``'s bulk seeding), plus the imported ``paper-2016``
session. The client is a small asyncio HTTP/1.1 client in this process, so on a small
machine it shares the CPU with the server: the figures are what a client sees.

Beside the latency, ``CPU ms/req`` is the CPU time the server processes (and, on
PostgreSQL, the database server's) spent per answered request, read from ``/proc``: on a
machine shared with other work it is steadier than the latency.

``python -m bench load`` runs only this benchmark. ``TRACKQA_BENCH_LOAD_S`` sets the
seconds per measurement (default 2); ``TRACKQA_BENCH_ENGINES`` (default
``sqlite,postgresql``) and ``TRACKQA_BENCH_WORKERS`` (default ``1,4``) narrow the grid.
``TRACKQA_BENCH_APP_DIR`` serves another checkout
of the project (e.g. an older revision, for a before/after comparison on one database);
``TRACKQA_BENCH_UVICORN_ARGS`` adds uvicorn options (e.g. ``--http h11 --loop asyncio``).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
N_DEVICES = 20
N_YEARS = 1
CLIENTS = (1, 10, 50)
WORKERS = tuple(int(w) for w in os.environ.get("TRACKQA_BENCH_WORKERS", "1,4").split(","))
ENGINES = {
    e.strip().lower()
    for e in os.environ.get("TRACKQA_BENCH_ENGINES", "sqlite,postgresql").split(",")
}
SECONDS = float(os.environ.get("TRACKQA_BENCH_LOAD_S", "2"))
WARMUP_S = 0.3
#: The live daily-quick session (200 s of tracker time) spans the whole load phase.
LIVE_SIM_SPEED = 8.0


# --------------------------------------------------------------------------- HTTP client


@dataclass
class Cell:
    name: str
    clients: int
    latencies_s: list[float] = field(default_factory=list)
    errors: int = 0
    elapsed_s: float = 0.0
    first_error: str | None = None
    cpu_s: float = math.nan
    warmup_n: int = 0  # answers during the warm-up, which the CPU time includes

    def stats(self) -> dict[str, float]:
        ms = np.array(self.latencies_s or [np.nan]) * 1000.0
        answered = max(1, len(self.latencies_s) + self.errors + self.warmup_n)
        return {
            "req_s": len(self.latencies_s) / self.elapsed_s if self.elapsed_s else 0.0,
            "p50_ms": float(np.percentile(ms, 50)),
            "p95_ms": float(np.percentile(ms, 95)),
            "p99_ms": float(np.percentile(ms, 99)),
            "n": len(self.latencies_s),
            "errors": self.errors,
            "cpu_ms_per_req": 1000.0 * self.cpu_s / answered,
        }


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    length = None
    chunked = False
    for line in lines[1:]:
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "content-length":
            length = int(value)
        elif key == "transfer-encoding" and "chunked" in value.lower():
            chunked = True
    if length is not None:
        return status, await reader.readexactly(length)
    if not chunked:
        raise RuntimeError("response without Content-Length")
    body = b""
    while True:
        size = int((await reader.readuntil(b"\r\n")).strip(), 16)
        body += await reader.readexactly(size + 2)
        if size == 0:
            return status, body


async def _client(
    host: str, port: int, path: str, token: str, cell: Cell, start: float, stop: float
) -> None:
    request = (
        f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nAuthorization: Bearer {token}\r\n"
        "Accept: application/json\r\n\r\n"
    ).encode()
    reader, writer = await asyncio.open_connection(host, port)
    try:
        while (now := time.perf_counter()) < stop:
            try:
                writer.write(request)
                status, body = await _read_response(reader)
            except (OSError, asyncio.IncompleteReadError, RuntimeError, ValueError) as exc:
                cell.errors += 1
                cell.first_error = cell.first_error or f"{type(exc).__name__}: {exc}"
                writer.close()
                reader, writer = await asyncio.open_connection(host, port)
                continue
            done = time.perf_counter()
            if now < start:
                cell.warmup_n += 1
                continue
            if status != 200:
                cell.errors += 1
                cell.first_error = cell.first_error or f"HTTP {status}: {body[:200]!r}"
            else:
                cell.latencies_s.append(done - now)
    finally:
        writer.close()


async def _load(
    host: str, port: int, path: str, token: str, cell: Cell, seconds: float = SECONDS
) -> None:
    t0 = time.perf_counter()
    start, stop = t0 + WARMUP_S, t0 + WARMUP_S + seconds
    await asyncio.gather(
        *(_client(host, port, path, token, cell, start, stop) for _ in range(cell.clients))
    )
    cell.elapsed_s = seconds


_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 0.01


def _cpu_s(pgid: int, postmaster: int | None) -> float:
    """CPU seconds so far of the server's process group and of the database server's
    processes (the postmaster and its children); NaN where ``/proc`` is unavailable."""
    total = 0.0
    try:
        entries = os.listdir("/proc")
    except OSError:
        return math.nan
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        ppid, pgrp = int(fields[1]), int(fields[2])
        if pgrp == pgid or (postmaster is not None and postmaster in (int(entry), ppid)):
            total += (int(fields[11]) + int(fields[12])) * _TICK_S
    return total


def _http(base: str, method: str, path: str, token: str, body: dict[str, Any] | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method)
    req.add_header("Authorization", f"Bearer {token}")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req, timeout=60) as r:
        raw = r.read()
    return json.loads(raw) if raw and raw[:1] in (b"{", b"[") else raw


# --------------------------------------------------------------------------- databases


@contextmanager
def _databases(tmp: Path) -> Iterator[list[tuple[str, str, int | None]]]:
    """(engine, URL, the database server's pid or None) for SQLite and PostgreSQL."""
    from tests.pgserver import PostgresUnavailableError, start_postgres, stop_postgres

    out: list[tuple[str, str, int | None]] = []
    if "sqlite" in ENGINES:
        out.append(("SQLite", f"sqlite:///{tmp / 'load.db'}", None))
    server = None
    try:
        if "postgresql" not in ENGINES:
            raise PostgresUnavailableError("not asked for (TRACKQA_BENCH_ENGINES)")
        server = start_postgres()
        server.admin_execute("CREATE DATABASE trackqa_load")
        postmaster = int((server.datadir / "postmaster.pid").read_text().split()[0])
        out.append(("PostgreSQL", server.url("trackqa_load"), postmaster))
    except PostgresUnavailableError as exc:
        print(f"  PostgreSQL skipped: {exc}")
    try:
        yield out
    finally:
        if server is not None:
            stop_postgres(server)


@dataclass
class Seeded:
    token: str
    device_id: int  # the device whose year-long trend is read
    result_session_id: int
    live_device_id: int
    phantom_id: int
    n_sessions: int
    seed_s: float


def _seed(url: str) -> Seeded:
    from app.api.tokens import issue_token
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session
    from app.jobs.worker import import_session
    from app.storage.engine import Database
    from app.storage.migrations import init_db
    from app.storage.models import Device, Phantom, User
    from bench.bench_service import _bulk_history, _fix_sequences

    init_db(url)
    db = Database(url)
    try:
        t0 = time.perf_counter()
        device_ids, n = _bulk_history(
            db, dt.datetime.now(dt.UTC).date(), n_devices=N_DEVICES, n_years=N_YEARS,
            full_documents=True,
        )  # fmt: skip
        _fix_sequences(db)
        sim = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=3)
        outcome = import_session(db, device_id=device_ids[0], poses=sim.poses, frames=sim.frames)
        if outcome.status != "completed":
            raise RuntimeError(f"bench import did not complete: {outcome}")
        with db.transaction() as s:
            user = User(name="bench-load", role="admin", active=True)
            s.add(user)
            live = Device(name="live IR", kind="ir", tracker_source="sim:polaris-like")
            phantom = Phantom(name="live hexapod", driver="hexapod", port_url="sim://")
            s.add_all([live, phantom])
            s.flush()
            secret, _ = issue_token(s, user)
            live_id, phantom_id = live.id, phantom.id
        if db.dialect == "postgresql":
            from sqlalchemy import text

            with db.engine.connect() as conn:
                conn.execution_options(isolation_level="AUTOCOMMIT").execute(text("VACUUM ANALYZE"))
        return Seeded(
            token=secret, device_id=device_ids[N_DEVICES // 2],
            result_session_id=outcome.session_id, live_device_id=live_id,
            phantom_id=phantom_id, n_sessions=n + 1, seed_s=time.perf_counter() - t0,
        )  # fmt: skip
    finally:
        db.dispose()


# --------------------------------------------------------------------------- servers


def _serve_command(port: int, workers: int) -> list[str]:
    """``trackqa serve --workers N`` when this version has it, else uvicorn's own CLI."""
    trackqa = Path(sys.executable).with_name("trackqa")
    help_text = subprocess.run(
        [str(trackqa), "serve", "--help"], capture_output=True, text=True, timeout=60
    ).stdout
    if "--workers" in help_text:
        return [
            str(trackqa), "serve", "--port", str(port), "--workers", str(workers),
            "--log-level", "info",
        ]  # fmt: skip
    return [
        sys.executable, "-m", "uvicorn", "--factory", "app.api:create_app",
        "--host", "127.0.0.1", "--port", str(port), "--workers", str(workers),
        "--no-access-log", "--log-level", "info",
        *os.environ.get("TRACKQA_BENCH_UVICORN_ARGS", "").split(),
    ]  # fmt: skip


@contextmanager
def _server(url: str, workers: int, tmp: Path) -> Iterator[tuple[str, int, int]]:
    """A server on a free port: yields its host, port and process group."""
    from tests.pgserver import free_port

    port = free_port()
    app_dir = Path(os.environ.get("TRACKQA_BENCH_APP_DIR") or REPO)
    env = {
        **os.environ,
        "PYTHONPATH": str(app_dir),
        "TRACKQA_DATABASE_URL": url,
        "TRACKQA_SIM_SPEED": str(LIVE_SIM_SPEED),
        "PYTHONUNBUFFERED": "1",
    }
    log_path = tmp / f"server-{port}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            _serve_command(port, workers), cwd=app_dir, env=env, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited: {log_path.read_text()[-2000:]}")
            # Every worker ran its start-up (a later one would mark a live session
            # interrupted: a known issue, fixed by database leases).
            started = log_path.read_text().count("Application startup complete")
            if started >= workers and _answers(f"http://127.0.0.1:{port}/api/v1/health"):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"server did not start: {log_path.read_text()[-2000:]}")
            time.sleep(0.2)
        yield "127.0.0.1", port, proc.pid
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status == 200
    except OSError:
        return False


def _live_check(base: str, token: str, session_id: int) -> str:
    """Wait for the live session to end; describe its status and any lost frame."""
    deadline = time.monotonic() + 120
    while True:
        sess = _http(base, "GET", f"/api/v1/sessions/{session_id}", token)
        if sess["status"] not in ("queued", "running", "analyzing"):
            break
        if time.monotonic() > deadline:
            return f"still {sess['status']} after 120 s"
        time.sleep(0.5)
    text = _http(base, "GET", f"/api/v1/sessions/{session_id}/frames.csv", token).decode()
    lines = text.splitlines()
    header = lines[0].split(",")
    k = header.index("device_frame")
    numbers = np.array([float(line.split(",")[k]) for line in lines[1:]])
    expected = np.arange(len(numbers), dtype=float)
    lost = "no frame lost" if np.array_equal(numbers, expected) else "FRAMES LOST"
    if len(numbers) and not np.array_equal(numbers, expected):
        gaps = int(np.sum(np.diff(numbers) != 1))
        lost += f" ({gaps} gaps, {int(numbers[-1]) + 1 - len(numbers)} missing)"
    return f"{sess['status']}, {len(numbers)} frames, {lost}"


# --------------------------------------------------------------------------- the run


def run() -> dict[str, Any]:
    sys.path.insert(0, str(REPO))
    results: dict[str, Any] = {}
    rows: list[tuple[str, int, str, int, dict[str, float]]] = []
    live_notes: list[str] = []
    with (
        tempfile.TemporaryDirectory(prefix="trackqa-load-") as tmp_name,
        _databases(Path(tmp_name)) as databases,
    ):
        tmp = Path(tmp_name)
        for engine, url, postmaster in databases:
            seeded = _seed(url)
            print(
                f"  {engine}: {seeded.n_sessions} sessions seeded in {seeded.seed_s:.1f} s",
                flush=True,
            )
            since = (dt.datetime.now(dt.UTC) - dt.timedelta(days=365)).strftime(
                "%Y-%m-%dT%H:%M:%SZ"
            )
            paths = {
                "health (baseline)": "/api/v1/health",
                "device list": "/api/v1/devices",
                "session result": f"/api/v1/sessions/{seeded.result_session_id}/result",
                "year-long trend": (
                    f"/api/v1/devices/{seeded.device_id}/trends?metric=max_rmse.si_mm&from={since}"
                ),
            }
            for workers in WORKERS:
                with _server(url, workers, tmp) as (host, port, pgid):
                    base = f"http://{host}:{port}"
                    # Every worker builds its routes and caches on first use: not measured.
                    for path in paths.values():
                        asyncio.run(_load(host, port, path, seeded.token, Cell("", 8), 1.0))
                    n_points = len(
                        _http(base, "GET", paths["year-long trend"], seeded.token)["points"]
                    )
                    live = _http(
                        base, "POST", "/api/v1/sessions", seeded.token,
                        {"device_id": seeded.live_device_id, "phantom_id": seeded.phantom_id,
                         "protocol": "daily-quick"},
                    )  # fmt: skip
                    for name, path in paths.items():
                        for clients in CLIENTS:
                            cell = Cell(name, clients)
                            cpu0 = _cpu_s(pgid, postmaster)
                            asyncio.run(_load(host, port, path, seeded.token, cell))
                            cell.cpu_s = _cpu_s(pgid, postmaster) - cpu0
                            stats = cell.stats()
                            if cell.first_error:
                                stats["first_error"] = cell.first_error  # type: ignore[assignment]
                            rows.append((engine, workers, name, clients, stats))
                            results[f"{engine}/{workers}w/{name}/{clients}c"] = stats
                    note = _live_check(base, seeded.token, live["id"])
                    live_notes.append(
                        f"  {engine}, {workers} worker(s): live session {live['id']}: {note}"
                    )
                    print(f"  {engine}, {workers} worker(s) done ({n_points}-point trend)",
                          flush=True)  # fmt: skip

    _print_table(rows)
    print("\n".join(live_notes))
    results["live"] = live_notes
    return results


def _print_table(rows: list[tuple[str, int, str, int, dict[str, float]]]) -> None:
    base = {(e, w, c): s["p95_ms"] for e, w, n, c, s in rows if n.startswith("health")}
    print(
        f"\n  {'engine':<10} {'workers':>7} {'endpoint':<18} {'clients':>7} {'req/s':>8} "
        f"{'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'errors':>6} {'×health p95':>11} "
        f"{'CPU ms/req':>10}"
    )
    for engine, workers, name, clients, s in rows:
        ratio = s["p95_ms"] / base[(engine, workers, clients)]
        print(
            f"  {engine:<10} {workers:>7} {name:<18} {clients:>7} {s['req_s']:>8.0f} "
            f"{s['p50_ms']:>8.1f} {s['p95_ms']:>8.1f} {s['p99_ms']:>8.1f} {s['errors']:>6} "
            f"{ratio:>11.1f} {s['cpu_ms_per_req']:>10.2f}"
        )
        if "first_error" in s:
            print(f"      first error: {s['first_error']}")


if __name__ == "__main__":
    run()
