"""``trackqa acquire --tracker ndi://…`` against ``trackqa ndi-sim`` driven by the simulated
phantom: a whole paper-2016 session matching the same seeds through ``sim:polaris-like``,
and every emulated fault end to end, with the session's result or error named."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.core.vocab import FRAME_STATUSES
from app.importers.csvfiles import read_frames_csv, read_poses_csv
from tests.ndi_session import (
    CLI,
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


def _acquire(
    tmp: Path, protocol: str, *faults: str
) -> tuple[subprocess.CompletedProcess[str], Path]:
    write_rom(tmp)
    args = [a for f in faults for a in ("--fault", f)]
    with ndi_sim(
        "--listen", "tcp://127.0.0.1:0", "--phantom-listen", "socket://127.0.0.1:0", *args,
        cwd=tmp,
    ) as (tracker, phantom):  # fmt: skip
        run = subprocess.run(
            [*CLI, "acquire", "--phantom", phantom, "--phantom-host", "127.0.0.1",
             "--tracker", f"{tracker}?rom=probe.rom", "--tracker-host", "127.0.0.1",
             "--protocol", protocol, "--speed", str(SPEED), "--quiet", "--out", "run"],
            cwd=tmp, capture_output=True, text=True, timeout=400,
        )  # fmt: skip
    return run, tmp / "run"


def test_paper_2016_through_ndi_matches_the_same_seeds_through_sim(
    tmp_path: Path, reference: dict[str, Any]
) -> None:
    run, out = _acquire(tmp_path, "paper-2016")
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("completed: 112 of 112 poses"), run.stdout
    meta = json.loads((out / "acquisition.json").read_text())
    stream = meta["tracker"]["stream"]
    assert meta["simulated"] is True and stream["emulated"] is True  # marked as simulated
    assert stream["bad_crc_replies"] == 0 and stream["restarts"] == 0
    poses, frames = read_poses_csv(out / "poses.csv"), read_frames_csv(out / "frames.csv")
    assert frames.device_frame is not None and frames.frame_status is not None
    # each camera frame once, in order; those no poll fetched are counted, not invented
    steps = np.diff(frames.device_frame)
    assert steps.min() >= 1
    assert int((steps - 1).sum()) <= stream["frames_not_fetched"]
    assert stream["frames"] >= len(frames) == meta["n_frames"]
    assert_matches_reference(analyse(poses, frames), reference)


def _status_counts(frames: Any) -> dict[str, int]:
    codes, counts = np.unique(frames.frame_status, return_counts=True)
    return {FRAME_STATUSES[int(c)]: int(n) for c, n in zip(codes, counts, strict=True)}


#: frames since TSTART: 117 to 167 s into daily-quick's 3.2 minutes, where its evaluation
#: poses are (where exactly depends on how long the start took on the emulator's clock)
WINDOW = "7000-10000"


def _named(doc: dict[str, Any]) -> set[str]:
    """The poses the result says had no frames to measure: lost evaluation poses, unused
    calibration poses."""
    lost = {p["pose_id"] for p in doc["evaluation"]["poses"] if p["lost_reason"]}
    unused = {c["pose_id"] for c in doc["calibration"]["residuals"]["poses"] if not c["used"]}
    return lost | unused


@pytest.mark.parametrize(
    ("fault", "status"),
    [(f"oov@{WINDOW}", "out_of_volume"), (f"partial@{WINDOW}", "partially_in_volume"),
     (f"missing@{WINDOW}", "missing")],
)  # fmt: skip
def test_frame_faults_end_to_end_are_never_counted_valid(
    tmp_path: Path, fault: str, status: str
) -> None:
    run, out = _acquire(tmp_path, "daily-quick", fault)
    assert run.returncode == 0, run.stderr
    frames = read_frames_csv(out / "frames.csv")
    counts = _status_counts(frames)
    assert counts.get(status, 0) > 100, counts
    assert frames.frame_status is not None
    bad = frames.frame_status == FRAME_STATUSES.index(status)  # type: ignore[arg-type]
    assert not frames.valid[bad].any()  # never counted valid
    if status != "missing":  # the pose the tracker sent is kept
        assert np.isfinite(frames.position_mm[bad]).all(axis=1).mean() > 0.95
    doc = analyse(read_poses_csv(out / "poses.csv"), frames)
    # the session's result names the poses the fault covered as lost tracking (the
    # 50 s window holds at least three whole evaluation dwells)
    lost = {w["pose_id"] for w in doc["warnings"] if w["code"] == "lost_tracking"}
    assert len(lost) >= 3, [w["message"] for w in doc["warnings"]]
    assert set(doc["evaluation"]["untracked"]) == lost
    for p in doc["evaluation"]["poses"]:
        if p["pose_id"] in lost:
            assert p["n_frames"] == 0 and not p["tracked"]


def test_bad_crc_replies_are_counted_and_the_session_completes(tmp_path: Path) -> None:
    run, out = _acquire(tmp_path, "daily-quick", "crc@200-219")
    assert run.returncode == 0, run.stderr
    meta = json.loads((out / "acquisition.json").read_text())
    assert meta["status"] == "completed"
    assert meta["tracker"]["stream"]["bad_crc_replies"] == 20


def test_a_short_stall_is_a_gap_the_result_names(tmp_path: Path) -> None:
    # 20 s of the emulator's clock (1 s of wall time, under the 2 s watchdog)
    run, out = _acquire(tmp_path, "daily-quick", "stall@600:20")
    assert run.returncode == 0, run.stderr
    frames = read_frames_csv(out / "frames.csv")
    assert np.diff(frames.t_s).max() > 15  # the camera's frames of the stall were not fetched
    doc = analyse(read_poses_csv(out / "poses.csv"), frames)
    assert _named(doc), "a 20 s gap leaves a pose without frames"


@pytest.mark.parametrize(
    ("fault", "reason"),
    [("drop@800", "stopped answering: no frame for 2 s"),
     ("stall@800:100", "stopped answering: no frame for 2 s"),
     ("disconnect@800", "closed the connection")],
)  # fmt: skip
def test_a_tracker_that_goes_away_fails_the_session_with_its_data_kept(
    tmp_path: Path, fault: str, reason: str
) -> None:
    run, out = _acquire(tmp_path, "daily-quick", fault)
    assert run.returncode == 1, run.stderr
    meta = json.loads((out / "acquisition.json").read_text())
    assert meta["status"] == "failed" and reason in meta["reason"], meta["reason"]
    assert reason in run.stderr
    poses, frames = read_poses_csv(out / "poses.csv"), read_frames_csv(out / "frames.csv")
    assert 0 < len(poses) < 25 and len(frames) > 0  # what came before is kept
