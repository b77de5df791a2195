"""A whole paper-2016 session through the room agent (its own process, against a real
``trackqa serve``) with ``trackqa ndi-sim`` as the tracker and the phantom it serves: the
frames, with their reasons, reach the server bit for bit, and the result is the one of the
same seeds through ``sim:polaris-like``."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.agent.conftest import REPO, TRACKQA, Stack, assert_bitwise_equal, journal_frames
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


def _done(stack: Stack, sid: int) -> bool:
    return stack.session(sid)["status"] not in ("queued", "running", "analyzing")


def test_paper_2016_through_the_agent_against_the_emulator(
    stack: Stack, tmp_path: Path, reference: dict[str, Any]
) -> None:
    rom_dir = tmp_path / "roms"
    rom_dir.mkdir()
    write_rom(rom_dir)
    with ndi_sim(
        "--listen", "tcp://127.0.0.1:0", "--phantom-listen", "socket://127.0.0.1:0", cwd=tmp_path
    ) as (tracker, phantom):  # fmt: skip
        sid = stack.queue("paper-2016")
        log = tmp_path / "ndi-agent.log"
        with open(log, "wb") as out:
            agent = subprocess.Popen(
                [*TRACKQA, "agent", "--server", stack.server.url, "--token", stack.agent_token,
                 "--phantom", "room-1", "--port", phantom, "--tracker", f"{tracker}?rom=probe.rom",
                 "--speed", str(SPEED), "--state-dir", str(tmp_path / "state"), "--poll", "0.2",
                 "--once"],
                stdout=out, stderr=subprocess.STDOUT, cwd=REPO,
                env={**os.environ, "TRACKQA_PHANTOM_HOSTS": "127.0.0.1",
                     "TRACKQA_TRACKER_HOSTS": "127.0.0.1", "TRACKQA_NDI_ROM_DIR": str(rom_dir)},
            )  # fmt: skip
            stack.agents.append(agent)
            stack.wait(lambda: _done(stack, sid), 400, "the session to end", poll_s=0.5)
    got = stack.session(sid)
    assert got["status"] == "completed", (got, log.read_text(errors="replace")[-3000:])
    assert agent.wait(60) == 0
    server = stack.server_frames(sid)
    local = journal_frames(stack.journal(sid))
    assert_bitwise_equal(server, local)
    assert server.frame_status is not None and local.frame_status is not None
    assert np.array_equal(server.frame_status, local.frame_status)  # the reasons arrive too
    assert server.valid.tolist() == (server.frame_status == 0).tolist()
    with stack.db.session() as s:
        from app.storage import repository as repo

        poses, frames = repo.load_raw(s, sid)
    assert len(poses) == 112
    assert_matches_reference(analyse(poses, frames), reference)
