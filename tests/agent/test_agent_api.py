"""The agent endpoints in-process (TestClient) on SQLite and PostgreSQL: idempotent and
ordered uploads, hostile bodies, leases, aborts and the claim race."""

from __future__ import annotations

import base64
import hashlib
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from app.agent.journal import block_body
from app.api.tokens import issue_agent_token
from app.core.data import FrameSet
from app.core.protocols import get_protocol
from app.jobs.agent import MAX_BLOCK_FRAMES, AgentSessions
from app.jobs.service import SessionService
from app.settings import Settings
from app.storage import leases
from app.storage import repository as repo
from app.storage.models import Phantom, QASession
from app.storage.rawcodec import _HEADER, MAGIC, encode_frames
from tests.api.conftest import Api, api_for

AGENT = "agent-0001"
PROTOCOL = get_protocol("daily-quick")


@dataclass
class Setup:
    api: Api
    token: str
    phantom_id: int
    device_id: int
    sid: int

    def h(self, token: str | None = None) -> dict[str, str]:
        return {"Authorization": f"Bearer {token or self.token}"}

    def put(self, seq: int, body: dict[str, Any], token: str | None = None) -> Any:
        return self.api.client.put(
            f"/api/v1/agent/sessions/{self.sid}/blocks/{seq}",
            json={**body, "agent_id": body.get("agent_id", AGENT)},
            headers=self.h(token),
        )

    def post(self, path: str, body: dict[str, Any]) -> Any:
        return self.api.client.post(f"/api/v1/agent{path}", json=body, headers=self.h())


def frames(n: int, t0: float = 0.0, seed: int = 0) -> FrameSet:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    valid = rng.random(n) > 0.1
    pos = rng.normal(size=(n, 3)) * 100
    pos[~valid] = np.nan  # an unseen marker: raw NaN, kept as is
    return FrameSet(
        t_s=t0 + np.arange(n) / 60.0,
        position_mm=pos,
        quat_wxyz=q,
        valid=valid,
        device_frame=np.arange(n, dtype=float),
    )


def pose_body(seq: int, k: int | None = None, fs: FrameSet | None = None) -> dict[str, Any]:
    pose = PROTOCOL.poses[seq if k is None else k]
    return block_body(
        seq, fs if fs is not None else frames(50, seed=seq), pose_id=pose.pose_id,
        phase=pose.phase, intended=pose.vector, achieved=pose.vector + 0.01,
        t_start_s=seq * 10.0, t_end_s=seq * 10.0 + 5,
    )  # fmt: skip


def _make(api: Api, name: str = "room-1") -> tuple[int, int, str]:
    dev = api.post(
        "/api/v1/devices",
        json={"name": f"dev-{name}", "kind": "ir", "tracker_source": "sim:polaris-like"},
    ).json()
    ph = api.post("/api/v1/phantoms", json={"name": name, "port_url": "/dev/ttyUSB0"})
    ph_id = ph.json()["id"]
    with api.db.session() as s:
        secret, _ = issue_agent_token(s, s.get(Phantom, ph_id))
        s.commit()
    return dev["id"], ph_id, secret


@pytest.fixture
def api(db_url: str) -> Iterator[Api]:
    """The app without its worker: nothing but the agent protocol runs sessions here."""
    yield from api_for(Settings(database_url=db_url, start_worker=False))


@pytest.fixture
def setup(api: Api) -> Setup:
    dev, ph, token = _make(api)
    agents = AgentSessions(api.db, lease_ttl_s=30.0)
    sess = agents.queue(device_id=dev, phantom_id=ph, protocol_name="daily-quick")
    st = Setup(api, token, ph, dev, sess.id)
    r = st.post("/claim", {"agent_id": AGENT, "phantom": "room-1"})
    assert r.status_code == 200, r.text
    assert r.json()["session_id"] == sess.id
    assert r.json()["protocol"]["name"] == "daily-quick"
    return st


def test_uploads_are_idempotent_ordered_and_never_rewritten(setup: Setup) -> None:
    b0 = pose_body(0)
    r = setup.put(0, b0)
    assert r.status_code == 201 and r.json()["stored"] is True
    r = setup.put(0, b0)  # a repeat after a lost answer: acknowledged, not stored twice
    assert r.status_code == 200 and r.json()["stored"] is False
    r = setup.put(0, pose_body(0, fs=frames(50, seed=99)))
    assert r.status_code == 409 and r.json()["code"] == "conflict"
    r = setup.put(2, pose_body(2))
    assert r.status_code == 409 and r.json()["code"] == "out_of_order"
    assert r.json()["expected_seq"] == 1
    assert setup.put(1, pose_body(1)).status_code == 201
    with setup.api.db.session() as s:  # the dashboard's progress follows the uploads
        progress = repo.get(s, QASession, setup.sid).progress
    assert progress is not None and (progress["k"], progress["n"]) == (2, len(PROTOCOL.poses))
    assert progress["pose_id"] == PROTOCOL.poses[1].pose_id
    with setup.api.db.session() as s:
        _, got = repo.load_raw(s, setup.sid)
        assert len(repo.get(s, QASession, setup.sid).pose_blocks) == 2
    want = FrameSet.concatenate([frames(50, seed=0), frames(50, seed=1)])
    assert encode_frames(got) == encode_frames(want)  # bit for bit, NaNs included
    # completion is refused until the server has every block the agent sent
    r = setup.post(
        f"/sessions/{setup.sid}/complete",
        {"agent_id": AGENT, "status": "aborted", "reason": "stop", "n_blocks": 3},
    )
    assert r.status_code == 409 and r.json() == {
        "detail": r.json()["detail"], "code": "missing_blocks", "n_blocks": 2,
    }  # fmt: skip
    r = setup.post(
        f"/sessions/{setup.sid}/complete",
        {"agent_id": AGENT, "status": "aborted", "reason": "stopped here", "n_blocks": 2},
    )
    assert r.status_code == 200 and r.json()["status"] == "aborted"
    with setup.api.db.session() as s:
        sess = repo.get(s, QASession, setup.sid)
        assert sess.status == "aborted" and sess.failure_reason == "stopped here"
        assert leases.lease_of(s, setup.sid) is None
    # a repeated completion is answered with the status; a late block of the ended run
    # (an agent's journal after a restart) is still taken: raw data is never dropped
    r = setup.post(
        f"/sessions/{setup.sid}/complete",
        {"agent_id": AGENT, "status": "aborted", "reason": "stopped here", "n_blocks": 2},
    )
    assert r.status_code == 200 and r.json()["status"] == "aborted"
    assert setup.put(2, block_body(2, frames(5, seed=3))).status_code == 201


def _blob_body(blob: bytes, n: int) -> dict[str, Any]:
    body = pose_body(0)
    body["frames"] = base64.b64encode(blob).decode()
    body["sha256"] = hashlib.sha256(blob).hexdigest()
    body["n_frames"] = n
    return body


def _bad_frames(kind: str) -> dict[str, Any]:
    fs = frames(20)
    if kind == "nan_time":
        fs.t_s[3] = np.nan
    elif kind == "inf_valid_position":
        fs.valid[4] = True
        fs.position_mm[4, 0] = np.inf
    body = pose_body(0, fs=fs)
    return body


def _status_frames(valid_with: float) -> dict[str, Any]:
    """Frames with NDI's reasons: a valid frame whose status says otherwise is hostile."""
    import dataclasses

    fs = frames(20)
    codes = np.where(fs.valid, 0.0, 3.0)
    codes[int(np.argmax(fs.valid))] = valid_with
    return pose_body(0, fs=dataclasses.replace(fs, frame_status=codes))


def _unknown_flag() -> dict[str, Any]:
    blob = bytearray(encode_frames(frames(20)))
    blob[4] |= 0x80
    return _blob_body(bytes(blob), 20)


def _zip_bomb() -> dict[str, Any]:
    # 10 frames announced, 64 MiB of zeros inside: refused without inflating it all
    body = zlib.compress(b"\0" * (64 << 20), 9)
    return _blob_body(_HEADER.pack(MAGIC, 1, 10) + body, 10)


def _huge_count() -> dict[str, Any]:
    n = MAX_BLOCK_FRAMES + 1
    return _blob_body(_HEADER.pack(MAGIC, 1, n) + zlib.compress(b""), min(n, MAX_BLOCK_FRAMES))


def _mutate(**changes: Any) -> dict[str, Any]:
    body = pose_body(0)
    body.update(changes)
    return body


HOSTILE: dict[str, tuple[Any, int, str]] = {
    "nan time": (lambda: _bad_frames("nan_time"), 422, "invalid_frames"),
    "inf in a valid frame": (lambda: _bad_frames("inf_valid_position"), 422, "invalid_frames"),
    "zip bomb": (_zip_bomb, 422, "invalid_frames"),
    "frame count over the limit": (_huge_count, 422, "invalid_frames"),
    "count mismatch": (lambda: _mutate(n_frames=21), 422, "invalid_frames"),
    "not base64": (lambda: _mutate(frames="%%%%"), 422, "invalid_frames"),
    "not a blob": (lambda: _blob_body(b"GIF89a" + b"\0" * 20, 0), 422, "invalid_frames"),
    "an unknown blob flag": (_unknown_flag, 422, "invalid_frames"),
    "a valid frame out of volume": (lambda: _status_frames(3.0), 422, "invalid_frames"),
    "an unknown frame status": (lambda: _status_frames(0.5), 422, "invalid_frames"),
    "checksum": (lambda: _mutate(sha256="0" * 64), 422, "checksum_mismatch"),
    "five-vector": (lambda: _mutate(intended=[0, 0, 0, 0, 0]), 422, "validation_error"),
    "huge time": (lambda: _mutate(t_start_s=1e300), 422, "validation_error"),
    "huge pose": (lambda: _mutate(achieved=[1e9, 0, 0, 0, 0, 0]), 422, "validation_error"),
    "pose not in protocol": (lambda: _mutate(pose_id="NOPE"), 422, "validation_error"),
    "intended differs": (lambda: _mutate(intended=[9, 9, 9, 0, 0, 0]), 422, "validation_error"),
    "unknown field": (lambda: _mutate(extra=1), 422, "validation_error"),
    "bad agent id": (lambda: _mutate(agent_id="x; DROP TABLE"), 422, "validation_error"),
    "negative count": (lambda: _mutate(n_frames=-1), 422, "validation_error"),
    "control chars": (lambda: _mutate(pose_id="CT01\x00"), 422, "validation_error"),
    "unknown dwell end": (lambda: _mutate(dwell_end="bored"), 422, "validation_error"),
    "huge move time": (lambda: _mutate(t_move_s=-1e300), 422, "validation_error"),
    "move time not a number": (lambda: _mutate(t_settled_s="soon"), 422, "validation_error"),
}


def test_a_repeat_matches_a_block_stored_at_another_zlib_level(
    setup: Setup, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A retry that spans an upgrade (the block was stored at zlib level 6) is the same
    block, not a conflict: the frames are compared, not the compressed bytes."""
    from app.storage import rawcodec
    from app.storage.models import PoseBlock

    fs = frames(50, seed=0)
    monkeypatch.setattr(rawcodec, "ZLIB_LEVEL", 6)  # the earlier version stores it
    assert setup.put(0, pose_body(0, fs=fs)).status_code == 201
    earlier = encode_frames(fs)
    monkeypatch.undo()
    with setup.api.db.session() as s:
        stored = s.get(PoseBlock, repo.get(s, QASession, setup.sid).pose_blocks[0].id)
        assert stored is not None and stored.frames == earlier != encode_frames(fs)
    r = setup.put(0, pose_body(0, fs=fs))
    assert r.status_code == 200 and r.json()["stored"] is False
    r = setup.put(0, pose_body(0, fs=frames(50, seed=99)))
    assert r.status_code == 409 and r.json()["code"] == "conflict"


def test_a_block_keeps_why_its_dwell_ended_and_its_move_times(setup: Setup) -> None:
    pose = PROTOCOL.poses[0]
    body = block_body(
        0, frames(50, seed=0), pose_id=pose.pose_id, phase=pose.phase, intended=pose.vector,
        achieved=pose.vector, t_start_s=3.0, t_end_s=8.0, dwell_end="target",
        t_move_s=0.5, t_settled_s=2.0,
    )  # fmt: skip
    assert setup.put(0, body).status_code == 201
    with setup.api.db.session() as s:
        (block,) = repo.get(s, QASession, setup.sid).pose_blocks
        assert (block.dwell_end, block.t_move_s, block.t_settled_s) == ("target", 0.5, 2.0)
        poses = repo.load_poses(s, setup.sid)
    assert poses.extra["dwell_end"] == ("target",)
    times = poses.move_times()
    assert times is not None and [list(t) for t in times] == [[0.5], [2.0]]


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_blocks_get_a_precise_4xx(setup: Setup, case: str) -> None:
    make, status, code = HOSTILE[case]
    r = setup.put(0, make())
    assert r.status_code == status, r.text
    assert r.json()["code"] == code and r.json()["detail"]
    with setup.api.db.session() as s:
        assert repo.get(s, QASession, setup.sid).pose_blocks == []


def test_hostile_paths_and_bodies(setup: Setup) -> None:
    c, h = setup.api.client, setup.h()
    for path in ("/api/v1/agent/sessions/0/heartbeat", f"/api/v1/agent/sessions/{2**40}/heartbeat"):
        r = c.post(path, json={"agent_id": AGENT}, headers=h)
        assert r.status_code == 422 and r.json()["code"] == "validation_error"
    r = c.put(f"/api/v1/agent/sessions/{setup.sid}/blocks/-1", json=pose_body(0), headers=h)
    assert r.status_code == 422
    r = c.put(f"/api/v1/agent/sessions/{setup.sid}/blocks/1", json={**pose_body(0),
              "agent_id": AGENT}, headers=h)  # fmt: skip
    assert r.status_code == 422  # path and body disagree
    raw = b'{"agent_id": "' + AGENT.encode() + b'", "status": "completed", "n_blocks": NaN}'
    r = c.post(f"/api/v1/agent/sessions/{setup.sid}/complete", content=raw,
               headers={**h, "content-type": "application/json"})  # fmt: skip
    assert r.status_code in (400, 422) and r.json()["code"]
    big = b'{"agent_id": "' + b"a" * (9 << 20) + b'"}'
    r = c.post(
        "/api/v1/agent/claim", content=big, headers={**h, "content-type": "application/json"}
    )
    assert r.status_code == 413 and r.json()["code"]
    r = c.post("/api/v1/agent/claim", json={"agent_id": AGENT, "phantom": "x" * 101}, headers=h)
    assert r.status_code == 422


def test_heartbeats_carry_the_abort_and_a_stranger_holds_no_lease(setup: Setup) -> None:
    hb = f"/sessions/{setup.sid}/heartbeat"
    r = setup.post(hb, {"agent_id": AGENT})
    assert r.status_code == 200 and r.json()["abort"] is None
    r = setup.post(hb, {"agent_id": "someone-else"})
    assert r.status_code == 409 and r.json()["code"] == "lease_lost"
    assert setup.put(0, {**pose_body(0), "agent_id": "someone-else"}).status_code == 409
    assert SessionService(setup.api.db).abort(setup.sid, "aborted by boss") is True
    r = setup.post(hb, {"agent_id": AGENT})
    assert r.json()["abort"] == "aborted by boss"


def test_the_server_never_runs_an_agent_phantoms_session(setup: Setup) -> None:
    svc = SessionService(setup.api.db)
    with pytest.raises(repo.ConflictError, match="room agent"):
        svc.create_acquisition(
            device_id=setup.device_id, phantom_id=setup.phantom_id, protocol_name="daily-quick"
        )
    with pytest.raises(repo.ConflictError):
        svc.claim_queued(setup.sid)


def test_exactly_one_of_two_racing_agents_claims_a_session(api: Api) -> None:
    dev, ph, _ = _make(api)
    agents = AgentSessions(api.db, lease_ttl_s=30.0)
    for rnd in range(10):
        sess = agents.queue(device_id=dev, phantom_id=ph, protocol_name="daily-quick")
        out: list[Any] = [None, None]
        barrier = threading.Barrier(2)

        def claim(k: int, barrier: threading.Barrier, out: list[Any], rnd: int) -> None:
            barrier.wait()
            out[k] = agents.claim(ph, f"racer-{rnd}-{k}x")

        threads = [threading.Thread(target=claim, args=(k, barrier, out, rnd)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        winners = [o for o in out if o is not None]
        assert len(winners) == 1, out
        assert winners[0]["session_id"] == sess.id
        with api.db.session() as s:
            assert repo.get(s, QASession, sess.id).status == "running"
        agents.complete(
            sess.id, ph, next(f"racer-{rnd}-{k}x" for k in range(2) if out[k]),
            status="failed", reason="race round over", n_blocks=0,
        )  # fmt: skip


def test_an_unclaimed_session_aborts_at_once_or_times_out(api: Api) -> None:
    dev, ph, _ = _make(api)
    agents = AgentSessions(api.db, claim_timeout_s=0.05)
    a = agents.queue(device_id=dev, phantom_id=ph, protocol_name="daily-quick")
    # nobody would act on an abort recorded in the queue's lease: it ends now
    assert SessionService(api.db).abort(a.id, "not today") is False
    b = agents.queue(device_id=dev, phantom_id=ph, protocol_name="daily-quick")
    import time

    time.sleep(0.1)
    with api.db.transaction() as s:
        assert leases.reap_expired(s) == [b.id]
    with api.db.session() as s:
        assert repo.get(s, QASession, a.id).status == "aborted"
        sb = repo.get(s, QASession, b.id)
        assert sb.status == "interrupted"
        assert "no room agent claimed it" in str(sb.failure_reason)


def test_decoding_checks_the_header_before_inflating() -> None:
    from app.jobs.agent import AgentError, decode_block_frames

    blob = encode_frames(frames(10))
    assert len(decode_block_frames(blob, 10)) == 10
    with pytest.raises(AgentError, match="holds 10 frames"):
        decode_block_frames(blob, 11)
    with pytest.raises(AgentError):
        decode_block_frames(struct.pack("<4sBQ", MAGIC, 1, 2**40), 2**40)
