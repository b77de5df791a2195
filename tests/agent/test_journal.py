"""The agent's journal: durable, append-only, and readable after a crash mid-write."""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np

from app.agent.journal import SessionJournal, block_body, pending_journals
from app.core.data import FrameSet
from app.storage.rawcodec import decode_frames, encode_frames


def _frames(n: int, seed: int) -> FrameSet:
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n, 3))
    pos[0] = [np.nan, -0.0, np.inf]  # raw values, kept bit for bit
    return FrameSet(
        t_s=np.arange(n) / 60.0, position_mm=pos, quat_wxyz=np.tile([1.0, 0, 0, 0], (n, 1)),
        valid=np.arange(n) % 3 != 0,
    )  # fmt: skip


def test_a_torn_last_line_is_ignored_and_nothing_else_is_lost(tmp_path: Path) -> None:
    j = SessionJournal(tmp_path, 7)
    j.write_claim({"session_id": 7, "protocol": {"name": "p"}})
    bodies = [block_body(k, _frames(10 + k, k)) for k in range(3)]
    for b in bodies:
        j.append(b)
    j.ack(0)
    j.ack(1)
    with open(j.dir / "blocks.log", "ab") as f:  # the process died while appending
        f.write(b'{"seq":3,"frames":"AAAA')
    again = SessionJournal(tmp_path, 7)
    assert again.blocks() == bodies
    assert again.acked() == {0, 1}
    assert again.claim() == {"session_id": 7, "protocol": {"name": "p"}}
    for k, b in enumerate(again.blocks()):
        got = decode_frames(base64.b64decode(b["frames"]))
        assert encode_frames(got) == encode_frames(_frames(10 + k, k))
    assert [x.session_id for x in pending_journals(tmp_path)] == [7]
    # appending after the torn line keeps both the old blocks and the new one
    fourth = block_body(3, _frames(5, 9))
    again.append(fourth)
    assert SessionJournal(tmp_path, 7).blocks() == [*bodies, fourth]
    again.end("completed", None, 3)
    assert again.ended() == {"status": "completed", "reason": None, "n_blocks": 3}
    again.mark_done()
    assert pending_journals(tmp_path) == []
    assert again.bytes_on_disk() > 0  # a done journal stays on disk
