"""A live session of an adaptive-dwell protocol in the service: stored, analysed, explained."""

from __future__ import annotations

from collections import Counter

from sqlalchemy import select

from app.core.protocols import get_protocol
from app.jobs.worker import SessionWorker
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import PoseBlock, QASession
from tests.db_factories import add_device, add_phantom


def _run(db: Database, worker: SessionWorker, protocol: str, profile: str = "srs") -> int:
    with db.transaction() as s:
        did = add_device(s, tracker_source="sim:polaris-like").id
        pid = add_phantom(s).id
    sess = worker.start_acquisition(
        device_id=did, phantom_id=pid, protocol_name=protocol, profile_name=profile
    )
    events = list(worker.subscribe(sess.id))
    assert [e["status"] for e in events if e["type"] == "status"][-1] == "completed", events[-1]
    return sess.id


def test_adaptive_session_records_and_shows_why_each_dwell_ended(
    db: Database, worker: SessionWorker
) -> None:
    quick = get_protocol("daily-quick").to_dict()
    definition = {k: v for k, v in quick.items() if k not in ("version", "builtin")}
    definition |= {"name": "daily-adaptive", "adaptive_dwell": {"max_dwell_s": 5.0}}
    with db.transaction() as s:
        repo.add_protocol_version(s, definition)
    sid = _run(db, worker, "daily-adaptive")
    with db.session() as s:
        blocks = list(
            s.scalars(
                select(PoseBlock).where(PoseBlock.session_id == sid, PoseBlock.pose_id.is_not(None))
            )
        )
        poses, _ = repo.load_raw(s, sid)
        doc = repo.current_result(s, sid).document
        assert repo.get(s, QASession, sid).status == "completed"
    assert {b.dwell_end for b in blocks} == {"target"}
    assert all(b.t_move_s <= b.t_settled_s <= b.t_start_s < b.t_end_s for b in blocks)
    assert poses.extra["dwell_end"] == ("target",) * len(poses)
    assert poses.move_times() is not None
    assert Counter(p["dwell_end"] for p in doc["evaluation"]["poses"]) == {"target": 10}
    # the clock offset is estimated from the recorded moves: ~0, not applied
    assert abs(doc["timing"]["estimated_offset_s"]) < 0.05 and not doc["timing"]["applied"]


def test_fixed_session_records_fixed_dwells(db: Database, worker: SessionWorker) -> None:
    sid = _run(db, worker, "daily-quick", "conventional")
    with db.session() as s:
        doc = repo.current_result(s, sid).document
    assert {p["dwell_end"] for p in doc["evaluation"]["poses"]} == {"fixed"}
    assert not doc["timing"]["applied"]
