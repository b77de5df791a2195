"""Many clients and several server processes on one database, over real HTTP.

Every server here is its own ``trackqa serve`` process (``tests/live_servers.py``); the
simulated phantom runs behind a real socket inside whichever process holds its lease.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest
from sqlalchemy import func, select

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.importers.csvfiles import frames_csv_text, poses_csv_text
from app.storage.engine import Database
from app.storage.models import AuditEvent, PoseBlock, QASession
from tests.api.conftest import make_tokens
from tests.db_factories import add_device, add_phantom
from tests.live_servers import HealthWatcher, ServerProcess, parse_sse

#: Race rounds of two simultaneous starts on one phantom (the issue asks for 50).
RACE_ROUNDS = int(os.environ.get("TRACKQA_RACE_ROUNDS", "50"))


@dataclass
class Setup:
    db: Database
    url: str
    tokens: dict[str, str]
    device_id: int
    phantom_id: int

    def h(self, role: str = "operator") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def session(self, sid: int) -> QASession:
        with self.db.session() as s:
            row = s.get(QASession, sid)
            assert row is not None
            return row

    def blocks(self, sid: int) -> int:
        with self.db.session() as s:
            return int(s.scalar(select(func.count()).where(PoseBlock.session_id == sid)) or 0)

    def wait_status(self, sid: int, pred, timeout_s: float = 120.0) -> QASession:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout_s
        while True:
            row = self.session(sid)
            if pred(row.status):
                return row
            assert time.monotonic() < deadline, f"session {sid} stuck in {row.status}"
            time.sleep(0.05)


@pytest.fixture
def setup(db_url: str) -> Iterator[Setup]:
    db = Database(db_url)
    tokens, _ = make_tokens(db)
    with db.transaction() as s:
        dev = add_device(s, tracker_source="sim:polaris-like").id
        ph = add_phantom(s).id
    try:
        yield Setup(db, db_url, tokens, dev, ph)
    finally:
        db.dispose()


def _start(c: httpx.Client, st: Setup) -> httpx.Response:
    return c.post(
        "/api/v1/sessions",
        headers=st.h(),
        json={"device_id": st.device_id, "phantom_id": st.phantom_id, "protocol": "daily-quick"},
    )


FINAL = ("completed", "failed", "aborted", "interrupted")


def test_two_processes_never_run_one_phantom_twice(setup: Setup) -> None:
    st = setup
    with (
        ServerProcess(st.url, sim_speed=math.inf) as a,
        ServerProcess(st.url, sim_speed=math.inf) as b,
        httpx.Client(base_url=a.base_url, timeout=60) as ca,
        httpx.Client(base_url=b.base_url, timeout=60) as cb,
    ):
        refused = 0
        for _ in range(RACE_ROUNDS):
            barrier = threading.Barrier(2)
            answers: list[httpx.Response] = []

            def race(
                c: httpx.Client, barrier: threading.Barrier = barrier, answers: list = answers
            ) -> None:
                barrier.wait()
                answers.append(_start(c, st))

            threads = [threading.Thread(target=race, args=(c,)) for c in (ca, cb)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
            codes = sorted(r.status_code for r in answers)
            assert codes in ([202, 202], [202, 409]), [r.text for r in answers]
            refused += codes.count(409)
            for r in answers:
                if r.status_code == 202:  # stop it through the other process: next round
                    other = (
                        cb
                        if r.url.host == ca.base_url.host and r.url.port == ca.base_url.port
                        else ca
                    )
                    sid = r.json()["id"]
                    ab = other.post(f"/api/v1/sessions/{sid}/abort", headers=st.h())
                    assert ab.status_code in (200, 409), ab.text  # 409: it had finished
                    st.wait_status(sid, lambda s: s in FINAL)
        with st.db.session() as s:
            rows = s.scalars(
                select(QASession).where(QASession.phantom_id == st.phantom_id)
                .order_by(QASession.started_at)
            ).all()  # fmt: skip
        assert RACE_ROUNDS <= len(rows) <= 2 * RACE_ROUNDS
        assert all(r.status in ("completed", "aborted") for r in rows), [
            (r.id, r.status, r.failure_reason) for r in rows
        ]
        # No two runs overlap: each started after the previous one had finished.
        overlaps = [
            (p.id, n.id) for p, n in itertools.pairwise(rows)
            if n.started_at < p.finished_at
        ]  # fmt: skip
        assert overlaps == []
        print(f"\n{RACE_ROUNDS} race rounds: {refused} refused with 409, 0 double runs")


def test_a_second_process_leaves_a_running_session_alone_and_abort_works_through_either(
    setup: Setup,
) -> None:
    st = setup
    with (
        # slow enough (daily-quick takes ~50 s) to outlast the second process's start-up,
        # which takes over 30 s on a loaded two-core machine
        ServerProcess(st.url, sim_speed=4.0) as a,
        httpx.Client(base_url=a.base_url, timeout=60) as ca,
    ):
        r = _start(ca, st)
        assert r.status_code == 202, r.text
        sid = r.json()["id"]
        deadline = time.monotonic() + 60
        while st.blocks(sid) < 2:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        n_before = st.blocks(sid)
        with ServerProcess(st.url, sim_speed=6.0) as b, httpx.Client(base_url=b.base_url) as cb:
            # b's start-up recovery saw a live lease: the session keeps running in a.
            assert st.session(sid).status == "running"
            assert cb.get(f"/api/v1/sessions/{sid}", headers=st.h()).json()["status"] == "running"
            # the phantom is a's: b refuses a second session on it
            assert _start(cb, st).status_code == 409
            done = st.wait_status(sid, lambda s: s in FINAL)
            assert (done.status, done.failure_reason) == ("completed", None)
            assert st.blocks(sid) > n_before
            with st.db.session() as s:
                assert not s.scalars(
                    select(AuditEvent).where(AuditEvent.action == "session.interrupted")
                ).all()

            stops: dict[str, float] = {}
            for via, client in (("the other process", cb), ("the running process", ca)):
                r = _start(ca, st)
                assert r.status_code == 202, r.text
                sid = r.json()["id"]
                while st.blocks(sid) < 2:
                    time.sleep(0.02)
                t0 = time.time()
                ab = client.post(f"/api/v1/sessions/{sid}/abort", headers=st.h())
                assert ab.status_code == 200, ab.text
                assert ab.json()["status"] == "aborted"
                row = st.session(sid)
                assert row.status == "aborted" and row.finished_at is not None
                stops[via] = row.finished_at.timestamp() - t0
                # the phantom really stopped: no pose block is added afterwards
                n = st.blocks(sid)
                time.sleep(1.0)
                assert st.blocks(sid) == n
            print(f"\nabort → phantom stopped and session ended: {stops}")
            # The goal is 1 s (one 0.25 s heartbeat plus stopping and storing the tail);
            # on a shared two-core machine under load it has reached 1.4 s, so the bound
            # here leaves room. Without the abort in the lease it would never stop.
            for via, dt_s in stops.items():
                assert dt_s < 2.0, f"abort through {via} took {dt_s:.2f} s"


# --------------------------------------------------------------------------- load


N_IMPORTS = int(os.environ.get("TRACKQA_LOAD_IMPORTS", "64"))
N_STREAMS = int(os.environ.get("TRACKQA_LOAD_STREAMS", "64"))


def test_many_imports_and_event_streams_during_a_live_session(setup: Setup) -> None:
    """64 imports (16 sharing one Idempotency-Key) and 64 event streams on a live session,
    through a pool of 5 connections: nothing fails, every stream ends with the final event,
    and /health keeps answering."""
    st = setup
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=3)
    files = {
        "poses": ("poses.csv", poses_csv_text(sim.poses).encode(), "text/csv"),
        "frames": ("frames.csv", frames_csv_text(sim.frames).encode(), "text/csv"),
    }
    env = {
        "TRACKQA_DB_POOL_SIZE": os.environ.get("TRACKQA_LOAD_POOL", "5"),
        "TRACKQA_DB_MAX_OVERFLOW": "0",
    }
    with ServerProcess(st.url, sim_speed=10.0, env=env) as srv:
        with httpx.Client(base_url=srv.base_url, timeout=60) as c:
            r = _start(c, st)
            assert r.status_code == 202, r.text
            sid = r.json()["id"]
        idle = HealthWatcher(srv.base_url)
        time.sleep(2.0)
        idle_s = [s for s, _ in idle.stop()]
        watcher = HealthWatcher(srv.base_url)
        try:
            result = asyncio.run(_load(srv.base_url, st, sid, files))
        finally:
            polled = watcher.stop()
    health = [s for s, _ in polled]
    result["health_codes"] = [code for _, code in polled]
    p50, p95 = statistics.median(health), sorted(health)[int(0.95 * (len(health) - 1))]
    print(
        f"\n{N_IMPORTS} imports + {N_STREAMS} streams: imports took {result['imports_s']:.1f} s;"
        f" /health n={len(health)} p50 {p50 * 1e3:.0f} ms p95 {p95 * 1e3:.0f} ms"
        f" max {max(health) * 1e3:.0f} ms"
        f" (idle before: p50 {statistics.median(idle_s) * 1e3:.0f} ms)"
    )
    assert result["import_codes"].count(201) == N_IMPORTS - 15  # 16 share one key
    assert result["import_codes"].count(200) == 15
    assert all(ev == ("status", "completed") for ev in result["finals"])
    assert len(result["finals"]) == N_STREAMS
    assert result["health_codes"] and set(result["health_codes"]) == {200}
    # Not a speed figure (those are in `make bench`): the API never stalled.
    assert max(health) < 5.0
    with st.db.session() as s:
        assert s.scalar(select(func.count()).select_from(QASession)) == 1 + N_IMPORTS - 15
    assert st.session(sid).status == "completed"


async def _load(base: str, st: Setup, sid: int, files: dict) -> dict:  # type: ignore[type-arg]
    limits = httpx.Limits(max_connections=N_IMPORTS + N_STREAMS + 8)
    async with httpx.AsyncClient(base_url=base, timeout=180, limits=limits) as c:

        async def follow() -> tuple[str, str]:
            last = ("", "")
            async with c.stream("GET", f"/api/v1/sessions/{sid}/events", headers=st.h()) as r:
                assert r.status_code == 200
                lines = [line async for line in r.aiter_lines()]
            for event, data in parse_sse(lines):
                last = (event, data.get("status", ""))
            return last

        async def upload(k: int) -> int:
            key = {"Idempotency-Key": "shared"} if k < 16 else {}
            r = await c.post(
                f"/api/v1/devices/{st.device_id}/imports",
                headers={**st.h(), **key},
                files=files,
                data={"format": "trackqa"},
            )
            return r.status_code

        streams = [asyncio.create_task(follow()) for _ in range(N_STREAMS)]
        await asyncio.sleep(0.5)
        t0 = time.perf_counter()
        codes = await asyncio.gather(*(upload(k) for k in range(N_IMPORTS)))
        imports_s = time.perf_counter() - t0
        finals = await asyncio.gather(*streams)
    return {
        "import_codes": list(codes),
        "finals": finals,
        "imports_s": imports_s,
    }
