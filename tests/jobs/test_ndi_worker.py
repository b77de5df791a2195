"""A whole paper-2016 session through the service's worker against ``trackqa ndi-sim``:
the tracker on a pty (``ndi:/dev/pts/N``), the phantom it serves over ``socket://``, on
SQLite and PostgreSQL; the same seeds through ``sim:polaris-like`` as the reference."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from app.core.vocab import FRAME_STATUSES
from app.jobs.worker import SessionWorker
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AuditEvent, QASession
from tests.db_factories import add_device, add_phantom
from tests.ndi_session import (
    SPEED,
    analyse,
    assert_matches_reference,
    ndi_sim,
    reference_document,
    write_rom,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return reference_document(tmp_path_factory.mktemp("reference"))


def test_paper_2016_through_the_worker_with_the_tracker_on_a_pty(
    db: Database, tmp_path: Path, reference: dict[str, Any]
) -> None:
    write_rom(tmp_path)
    with ndi_sim("--pty", "--phantom-listen", "socket://127.0.0.1:0", cwd=tmp_path) as (
        tracker,
        phantom,
    ):
        assert tracker.startswith("ndi:/dev/pts/")
        with db.transaction() as s:
            did = add_device(s, tracker_source=f"{tracker}?rom=probe.rom").id
            pid = add_phantom(s, port_url=phantom).id
        worker = SessionWorker(
            db, sim_speed=SPEED, phantom_hosts=("127.0.0.1",), ndi_rom_dir=str(tmp_path)
        )
        worker.start()
        try:
            sess = worker.start_acquisition(
                device_id=did, phantom_id=pid, protocol_name="paper-2016"
            )
            assert worker.wait(sess.id, 400)
        finally:
            worker.shutdown()
    with db.session() as s:
        row = repo.get(s, QASession, sess.id)
        assert row.status == "completed", row.status_reason
        poses, frames = repo.load_raw(s, sess.id)
        events = {
            e.action: e.detail
            for e in s.scalars(
                select(AuditEvent).where(
                    AuditEvent.entity == "session", AuditEvent.entity_id == str(sess.id)
                )
            )
        }
    assert len(poses) == 112
    # the reasons per frame are stored with the raw frames
    assert frames.frame_status is not None and frames.device_frame is not None
    statuses = {FRAME_STATUSES[int(c)] for c in np.unique(frames.frame_status)}
    assert statuses <= {"ok", "missing"}  # the preset's rare dropouts are missing
    assert frames.valid.tolist() == (frames.frame_status == 0).tolist()
    stream = events["session.tracker"]
    assert stream["emulated"] is True and stream["bad_crc_replies"] == 0
    assert "session.simulated" in events  # emulated data is marked
    assert_matches_reference(analyse(poses, frames), reference)
