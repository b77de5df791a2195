"""A long import's blocks are compressed on several threads: the same bytes as one by one."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.storage import repository as repo
from app.storage.db import Database
from app.storage.models import PoseBlock
from app.storage.rawcodec import encode_frames
from app.storage.repository import raw
from tests.db_factories import add_device
from tests.storage.test_rawcodec import assert_bit_exact


def test_parallel_encoding_stores_the_serial_bytes(
    db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    sim = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=5)
    frames = sim.frames
    monkeypatch.setattr(raw, "PARALLEL_ENCODE_FRAMES", 1)
    monkeypatch.setattr(raw.os, "cpu_count", lambda: 3)
    with db.transaction() as s:
        dev = add_device(s)
        sid = repo.create_session(s, device_id=dev.id, profile_name="srs", profile_version=1).id
        repo.save_raw(s, sid, sim.poses, frames)
    slices = raw.split_frames(sim.poses, frames)
    # one block per pose, and one for the frames after the last pose if there are any
    kept = slices[:-1] + [sl for sl in slices[-1:] if sl.stop > sl.start]
    want = [encode_frames(raw.take_frames(frames, sl)) for sl in kept]
    with db.session() as s:
        got = list(
            s.scalars(
                select(PoseBlock.frames)
                .where(PoseBlock.session_id == sid)
                .order_by(PoseBlock.index)
            )
        )
        _, loaded = repo.load_raw(s, sid)
    assert got == want
    assert_bit_exact(frames, loaded)
