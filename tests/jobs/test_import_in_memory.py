"""An import is analysed from the frames in memory; the result must be the one the stored
(decoded) raw data gives, and with the poses as stored (an all-NaN achieved column, say)."""

from __future__ import annotations

import dataclasses

import numpy as np

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.jobs.analysis import analyze_session
from app.jobs.worker import import_session
from app.storage import repository as repo
from app.storage.engine import Database
from tests.db_factories import add_device


def test_in_memory_analysis_equals_the_analysis_of_what_was_stored(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=21)
    # achieved all NaN in memory is stored as "no achieved pose": both must analyse alike
    poses = dataclasses.replace(sim.poses, achieved=np.full_like(sim.poses.intended, np.nan))
    with db.transaction() as s:
        did = add_device(s).id
    out = import_session(db, device_id=did, poses=poses, frames=sim.frames)
    assert out.created and out.status == "completed"
    with db.transaction() as s:
        first = repo.current_result(s, out.session_id)
        assert first is not None
        again = analyze_session(s, out.session_id)  # from the decoded blocks
        assert again.id != first.id
        assert again.document == first.document
        assert first.document["evaluation"]["poses"][0]["n_frames"] > 0
