"""The room agent as its own process against a real ``trackqa serve`` process, on SQLite
and PostgreSQL, with the phantom simulator over ``socket://`` and a seeded ``sim:``
tracker: a complete session, a killed agent, a server outage and an abort."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.agent.conftest import (
    Stack,
    assert_bitwise_equal,
    journal_frames,
    make_stack,
)


def _done(stack: Stack, sid: int) -> bool:
    return stack.session(sid)["status"] not in ("queued", "running", "analyzing")


def test_a_session_completes_with_every_frame_bit_for_bit(stack: Stack) -> None:
    sid = stack.queue()
    stack.start_agent("--once", "--seed", "1234")
    stack.wait(lambda: _done(stack, sid), 90, "the session to end")
    got = stack.session(sid)
    assert got["status"] == "completed", (got, stack.logs())
    assert got["verdict"] in ("ok", "tolerance", "action") and got["result_id"]

    journal = stack.journal(sid)
    assert journal.done
    server = stack.server_frames(sid)
    local = journal_frames(journal)
    # 25 poses of daily-quick plus the frames after the last one
    assert stack.n_blocks(sid) == len(journal.blocks()) in (25, 26)
    # No frame lost or doubled anywhere: the tracker's frame counter runs 0, 1, ... n-1.
    assert server.device_frame is not None and len(server) > 25 * 20
    assert np.array_equal(server.device_frame, np.arange(len(server)))
    assert_bitwise_equal(server, local)
    # The seed reached the tracker: the simulated tracker's noise is reproducible.
    claim = journal.claim()
    assert claim is not None and claim["session_id"] == sid
    summary = json.loads((journal.dir / "summary.json").read_text())
    assert summary["n_frames"] == len(server)
    assert stack.agents[0].wait(30) == 0
    # The dashboard's phantom row shows the agent and when it was last heard from.
    with stack.client() as c:
        ph = c.get(f"/api/v1/phantoms/{stack.phantom_id}").json()
    assert ph["attachment"] == "agent" and ph["agent_seen_at"] is not None


@pytest.fixture
def short_lease_stack(db_url: str, tmp_path: Path) -> Iterator[Stack]:
    # A short agent lease, so the server gives a dead agent's session up within seconds.
    yield from make_stack(db_url, tmp_path, {"TRACKQA_AGENT_LEASE_TTL_S": "2"})


def test_a_killed_agent_leaves_an_interrupted_session_with_its_data(
    short_lease_stack: Stack,
) -> None:
    stack = short_lease_stack
    sid = stack.queue()
    agent = stack.start_agent()
    stack.wait(lambda: stack.n_blocks(sid) >= 3, 60, "three blocks on the server")
    agent.kill()  # SIGKILL: no chance to stop the phantom or report
    agent.wait(10)
    n_at_kill = stack.n_blocks(sid)
    took = stack.wait(lambda: _done(stack, sid), 30, "the session to be given up")
    got = stack.session(sid)
    assert got["status"] == "interrupted", (got, stack.logs())
    assert "room agent stopped sending heartbeats" in str(got["failure_reason"])
    assert stack.n_blocks(sid) >= n_at_kill >= 3
    server = stack.server_frames(sid)
    local = journal_frames(stack.journal(sid))
    # What the server has is exactly the start of what the agent recorded.
    assert len(local) >= len(server) > 0
    assert_bitwise_equal(server, _prefix(local, server))
    assert took < 15
    # A restarted agent sends what the dead one journalled but never got acknowledged.
    stack.start_agent("--once")
    stack.wait(lambda: stack.n_blocks(sid) == len(stack.journal(sid).blocks()), 30, "the journal")
    assert_bitwise_equal(stack.server_frames(sid), journal_frames(stack.journal(sid)))
    assert stack.session(sid)["status"] == "interrupted"


def test_a_restarted_agent_sends_its_journal_and_ends_the_dead_run_at_once(
    stack: Stack,
) -> None:
    sid = stack.queue()
    agent = stack.start_agent()
    stack.wait(lambda: stack.n_blocks(sid) >= 3, 60, "three blocks on the server")
    agent.kill()
    agent.wait(10)
    t0 = time.monotonic()
    stack.start_agent("--once")  # same state directory: it finds the journal
    # well before the 30 s agent lease would have expired
    stack.wait(lambda: _done(stack, sid), 20, "the dead run to be reported")
    got = stack.session(sid)
    assert got["status"] == "interrupted", (got, stack.logs())
    assert "room agent stopped mid-run" in str(got["failure_reason"])
    assert time.monotonic() - t0 < 20
    assert_bitwise_equal(stack.server_frames(sid), journal_frames(stack.journal(sid)))
    assert stack.journal(sid).done


def _prefix(local, server):  # type: ignore[no-untyped-def]
    from app.storage.repository import take_frames

    return take_frames(local, slice(0, len(server)))


@pytest.fixture
def outage_stack(db_url: str, tmp_path: Path) -> Iterator[Stack]:
    # The agent's lease outlives a 10 s outage plus the server's restart.
    # (a loaded machine may take many seconds to restart the server).
    yield from make_stack(db_url, tmp_path, {"TRACKQA_AGENT_LEASE_TTL_S": "90"})


def test_a_server_outage_of_10_s_still_gives_a_completed_session(
    outage_stack: Stack,
) -> None:
    stack = outage_stack
    sid = stack.queue()
    stack.start_agent("--once")
    stack.wait(lambda: stack.n_blocks(sid) >= 3, 60, "three blocks on the server")
    stack.server.kill()
    n_before = len(stack.journal(sid).blocks())
    time.sleep(10.0)
    n_during = len(stack.journal(sid).blocks())
    stack.server.start()
    t_back = time.monotonic()
    stack.wait(lambda: _done(stack, sid), 90, "the session to end")
    got = stack.session(sid)
    assert got["status"] == "completed", (got, stack.logs())
    journal = stack.journal(sid)
    assert n_during > n_before  # the run went on and buffered while the server was away
    assert_bitwise_equal(stack.server_frames(sid), journal_frames(journal))
    summary = json.loads((journal.dir / "summary.json").read_text())
    assert summary["longest_outage_s"] >= 9.0
    assert summary["max_unacked_blocks"] >= n_during - n_before
    print(
        f"outage: {n_during - n_before} blocks buffered, {summary['max_unacked_bytes']} bytes"
        f" unacknowledged at most, completed {time.monotonic() - t_back:.1f} s after restart,"
        f" caught up {summary['catch_up_s']:.2f} s after the server answered"
    )


def test_an_abort_through_the_api_stops_the_agents_phantom_within_1_s(stack: Stack) -> None:
    sid = stack.queue()
    stack.start_agent("--once")
    stack.wait(lambda: stack.n_blocks(sid) >= 2, 60, "two blocks on the server")
    stops: list[float] = []
    handle = stack.sim.handle_line

    def timed(raw: bytes) -> bytes | None:  # the moment a STOP reaches the phantom
        if b"STOP" in raw:
            stops.append(time.monotonic())
        return handle(raw)

    stack.sim.handle_line = timed  # type: ignore[method-assign]
    t0 = time.monotonic()
    with stack.client() as c:
        r = c.post(f"/api/v1/sessions/{sid}/abort")
    assert r.status_code == 200, r.text
    stack.wait(lambda: bool(stops), 5, "a STOP at the phantom", poll_s=0.005)
    latency = stops[0] - t0
    assert latency < 1.0, latency
    stack.wait(lambda: _done(stack, sid), 30, "the session to end")
    got = stack.session(sid)
    assert got["status"] == "aborted", (got, stack.logs())
    assert "boss" in str(got["failure_reason"])
    assert stack.n_blocks(sid) >= 2  # the data so far is kept
    assert_bitwise_equal(stack.server_frames(sid), journal_frames(stack.journal(sid)))
    print(f"abort: STOP reached the phantom {latency * 1000:.0f} ms after the request")


def test_an_agent_token_is_scoped_to_its_phantom(stack: Stack) -> None:
    with stack.client() as c:
        other = c.post("/api/v1/phantoms", json={"name": "room-2", "port_url": "sim://",
                                                  "attachment": "agent"}).json()  # fmt: skip
    other_token = _trackqa_token(stack, "room-2")
    sid = stack.queue()
    with stack.client(stack.agent_token) as c:
        for path in ("/api/v1/devices", "/api/v1/phantoms", f"/api/v1/sessions/{sid}",
                     f"/api/v1/devices/{stack.device_id}", "/api/v1/audit",
                     f"/api/v1/sessions/{sid}/frames.csv"):  # fmt: skip
            r = c.get(path)
            assert r.status_code == 403, (path, r.status_code)
            assert r.json()["code"] == "forbidden"
        r = c.post("/api/v1/sessions", json={"device_id": stack.device_id, "phantom_id": 1})
        assert r.status_code == 403
        r = c.post(f"/api/v1/sessions/{sid}/abort")
        assert r.status_code == 403
        # claiming under another phantom's name
        r = c.post("/api/v1/agent/claim", json={"agent_id": "a" * 16, "phantom": "room-2"})
        assert r.status_code == 403 and r.json()["code"] == "forbidden"
    # The other phantom's agent cannot see, claim or touch this phantom's session.
    with stack.client(other_token) as c:
        r = c.post("/api/v1/agent/claim", json={"agent_id": "b" * 16, "phantom": "room-2"})
        assert r.status_code == 204
        r = c.post(f"/api/v1/agent/sessions/{sid}/heartbeat", json={"agent_id": "b" * 16})
        assert r.status_code == 404 and r.json()["code"] == "not_found"
    # A user's token is not an agent's.
    with stack.client() as c:
        r = c.post("/api/v1/agent/claim", json={"agent_id": "c" * 16, "phantom": "room-1"})
        assert r.status_code == 403
    with httpx.Client(base_url=stack.server.url) as c:
        r = c.post("/api/v1/agent/claim", json={"agent_id": "c" * 16, "phantom": "room-1"})
        assert r.status_code == 401
    assert other["attachment"] == "agent"
    assert stack.session(sid)["status"] == "queued"  # nobody claimed it


def _trackqa_token(stack: Stack, phantom: str) -> str:
    from tests.agent.conftest import trackqa

    return trackqa("token", "issue", "--agent", "--phantom", phantom, "--db", stack.server.db_url)
