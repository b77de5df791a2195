"""Whole acquisitions: paper-2016 against the simulated phantom, analysed; the CLI end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.cli import main
from app.core.clock import RealClock, SimClock
from app.core.data import FrameSet, PoseTable
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.core.timing import estimate_time_offset
from app.core.vocab import AXES
from app.hardware.phantom import PhantomSimulator, SerialPhantom, open_phantom
from app.hardware.runner import TrajectoryRunner
from app.hardware.trackers import open_tracker
from app.importers.csvfiles import (
    frames_csv_text,
    parse_frames_csv,
    parse_poses_csv,
    poses_csv_text,
    read_frames_csv,
    read_poses_csv,
)
from app.qa import TrackingQA
from tests.paper import TABLE_I_MAX
from tests.recordings import TWO_POSES

pytestmark = pytest.mark.timeout(120)
PAPER = get_protocol("paper-2016")
#: the installed console script (``pip install -e .`` puts it beside the interpreter)
CLI = [str(Path(sys.executable).with_name("trackqa"))]
ENV = {**os.environ, "COLUMNS": "120"}


def read_run(out: Path) -> tuple[PoseTable, FrameSet]:
    """The poses.csv and frames.csv that ``trackqa acquire`` wrote to ``out``."""
    return read_poses_csv(out / "poses.csv"), read_frames_csv(out / "frames.csv")


def max_rmse(doc: dict) -> np.ndarray:
    return np.array([doc["evaluation"]["max_rmse"][k] for k in AXES])


@pytest.mark.parametrize("preset", ["polaris-like", "hd-surface-like"])
def test_paper_2016_acquisition_then_analysis(preset: str) -> None:
    clock = SimClock()
    phantom = open_phantom("sim://?seed=11", clock=clock)
    try:
        tracker = open_tracker(f"sim:{preset}", phantom=phantom, clock=clock, seed=11)
        res = TrajectoryRunner(phantom, tracker, PAPER, clock=clock).run()
    finally:
        phantom.close()
    assert res.status == "completed" and len(res.poses) == len(PAPER) == 112
    # Phantom and tracker share one clock, so the true offset is 0. The analysis estimates
    # it (auto mode) from the runner's recorded moves: the phantom's response time (moves
    # of 0.3-3 s, each as long as its longest strut stroke) is not read as a clock offset.
    doc = TrackingQA(res.poses, res.frames).analyze(profile="srs").to_dict()
    timing = doc["timing"]
    assert timing["source"] == "estimated" and timing["reliable"], timing
    assert abs(timing["estimated_offset_s"]) < 0.05, timing
    assert not timing["applied"] and timing["time_offset_s"] == 0.0
    assert res.poses.move_times() is not None
    # Written as trackqa acquire writes the files and read back, it analyses the same (the
    # poses bit-exactly; frames.csv rounds times to 1 µs and positions to 1 nm).
    file_doc = (
        TrackingQA(
            parse_poses_csv(poses_csv_text(res.poses)),
            parse_frames_csv(frames_csv_text(res.frames)),
        )
        .analyze(profile="srs")
        .to_dict()
    )
    file_timing = file_doc["timing"]
    assert file_timing["estimated_offset_s"] == pytest.approx(
        timing["estimated_offset_s"], abs=1e-6
    )
    for key in ("applied", "reliable", "source", "time_offset_s"):
        assert file_timing[key] == timing[key], key
    assert file_doc["warnings"] == doc["warnings"]
    assert file_doc["verdict"]["status"] == doc["verdict"]["status"]
    np.testing.assert_allclose(max_rmse(file_doc), max_rmse(doc), atol=1e-6)
    if preset == "polaris-like":  # a real offset on the same recording is still found
        late = estimate_time_offset(res.poses, res.frames.shifted(0.6))
        assert late.reliable and abs(late.offset_s + 0.6) < 0.05, late

    # the calibration finds the tracker's hidden extrinsics
    truth = tracker.extrinsics  # type: ignore[attr-defined]
    cal = doc["calibration"]
    R_err = Rotation.from_matrix(cal["R_HA"]) * Rotation.from_matrix(truth["R_HA"]).inv()
    assert np.degrees(R_err.magnitude()) < 0.3
    np.testing.assert_allclose(cal["delta_HN_mm"], truth["delta_HN_mm"], atol=1.5)

    # verdict and RMSE as the preset's own simulated session gives them, and near Table I
    ref = simulate_session(PAPER, preset, seed=11)
    ref_doc = TrackingQA(ref.poses, ref.frames).analyze(profile="srs", time_offset_s=0.0)
    ref_doc = ref_doc.to_dict()
    assert doc["verdict"]["status"] == ref_doc["verdict"]["status"] == "ok"
    got, want = max_rmse(doc), max_rmse(ref_doc)
    tol = np.array([0.12] * 3 + [0.03] * 3)
    assert np.all(np.abs(got - want) <= tol), (got, want)
    assert np.all(np.abs(got - np.array(TABLE_I_MAX[preset])) <= tol), got
    # the surface tracker loses the same poses (it sees the same achieved motion)
    assert doc["evaluation"]["untracked"] == ref_doc["evaluation"]["untracked"]
    if preset == "hd-surface-like":
        assert len(doc["evaluation"]["untracked"]) > 0


def test_acquire_cli_then_analyze(tmp_path: Path) -> None:
    out = tmp_path / "run"
    acq = subprocess.run(
        [*CLI, "acquire", "--phantom", "sim://?seed=3", "--tracker", "sim:polaris-like",
         "--protocol", "paper-2016", "--out", str(out), "--speed", "max", "--seed", "8"],
        capture_output=True, text=True, env=ENV, timeout=100,
    )  # fmt: skip
    assert acq.returncode == 0, acq.stderr
    assert acq.stdout.startswith("completed: 112 of 112 poses")
    assert "112/112" in acq.stderr  # the progress bar
    meta = json.loads((out / "acquisition.json").read_text())
    assert meta["status"] == "completed" and meta["n_poses"] == 112
    poses, frames = read_run(out)
    assert poses.achieved is not None and len(poses) == 112
    assert 0 < np.abs(poses.achieved - poses.intended).max() < 0.2
    assert len(frames) == meta["n_frames"] and frames.device_frame is not None
    # the runner's record of every pose: why its dwell ended, when its move ran
    assert poses.extra["dwell_end"] == ("fixed",) * 112
    moves = poses.move_times()
    assert moves is not None
    assert np.all(poses.t_end_s[:-1] <= moves[0][1:]) and np.all(moves[1] <= poses.t_start_s)
    assert 0.3 < np.median(moves[1] - moves[0]) < 3.0  # a hexapod's moves take time

    ana = subprocess.run(
        [*CLI, "analyze", str(out / "poses.csv"), str(out / "frames.csv"), "--json"],
        capture_output=True, text=True, env=ENV, timeout=100,
    )  # fmt: skip
    assert ana.returncode == 0, ana.stderr
    doc = json.loads(ana.stdout)
    assert doc["verdict"]["status"] == "ok"
    # One clock for phantom and tracker: the true offset is 0. Centred on the recorded
    # moves, the phantom's response time is not read as an offset (it was -0.21 s, applied).
    timing = doc["timing"]
    assert timing["source"] == "estimated" and timing["reliable"], timing
    assert abs(timing["estimated_offset_s"]) < 0.05, timing
    assert timing["applied"] is False and timing["time_offset_s"] == 0.0 == doc["time_offset_s"]
    assert not [w for w in doc["warnings"] if w["code"].startswith("clock_offset")]
    assert "not applied" in ana.stderr
    truth = meta["simulated_truth"]["extrinsics"]
    np.testing.assert_allclose(doc["calibration"]["delta_HN_mm"], truth["delta_HN_mm"], atol=1.5)
    assert np.all(max_rmse(doc)[:3] < 0.4) and np.all(max_rmse(doc)[3:] < 0.12)


def test_acquire_ctrl_c_stops_the_phantom_and_keeps_the_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [*CLI, "acquire", "--phantom", "sim://", "--tracker", "sim:polaris-like",
         "--protocol", "paper-2016", "--out", str(out), "--speed", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    try:
        # the files grow pose by pose: wait for two poses, then press Ctrl-C
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            p = out / "poses.csv"
            if p.exists() and len(p.read_text().splitlines()) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        partial, partial_frames = read_run(out)
        assert len(partial) >= 2 and len(partial_frames) > 0
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert stdout.startswith("aborted: ")
    assert "interrupted at pose" in stderr
    meta = json.loads((out / "acquisition.json").read_text())
    assert meta["status"] == "aborted" and 0 < meta["n_poses"] < 112
    poses, frames = read_run(out)
    assert len(poses) == meta["n_poses"] and len(frames) == meta["n_frames"] > 0
    assert frames.t_s[-1] >= poses.t_end_s[-1]
    assert poses.pose_id[: len(partial)] == partial.pose_id
    assert not list(out.glob("*.part"))


def test_acquire_refuses_speed_for_real_hardware(tmp_path: Path, capsys) -> None:
    rc = main(["acquire", "--phantom", "/dev/ttyUSB7", "--tracker", "sim:polaris-like",
               "--protocol", "daily-quick", "--out", str(tmp_path), "--speed", "10"])  # fmt: skip
    assert rc == 2
    assert "--speed applies only to simulated hardware" in capsys.readouterr().err
    rc = main(["acquire", "--phantom", "sim://", "--tracker", "sim:polaris-like",
               "--protocol", "daily-quick", "--out", str(tmp_path), "--speed", "fast"])  # fmt: skip
    assert rc == 2
    assert "--speed 'fast': expected a positive number or 'max'" in capsys.readouterr().err
    assert not (tmp_path / "poses.csv").exists()


@pytest.mark.parametrize("mode", ["socket", "pty"])
def test_phantom_sim_command_serves_the_driver(mode: str) -> None:
    args = ["--listen", "socket://127.0.0.1:0"] if mode == "socket" else ["--pty"]
    proc = subprocess.Popen(
        [*CLI, "phantom-sim", *args, "--speed", "20", "--fault", "garble@1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        where = proc.stdout.readline().strip()
        if mode == "socket":
            assert where.startswith("socket://127.0.0.1:")
        else:
            assert where.startswith("/dev/")
        with SerialPhantom(where, clock=RealClock()) as drv:
            assert drv.identify().startswith("trackqa-sim")
            assert drv.retry_counts["checksum"] == 1  # the injected garbled reply
            drv.move_to([0.0, 3.0, 0.0, 0.0, 1.0, 0.0])
            np.testing.assert_allclose(drv.wait_settled(10.0), [0, 3, 0, 0, 1, 0], atol=0.2)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_phantom_sim_command_errors(capsys) -> None:
    assert main(["phantom-sim", "--listen", "tcp://x"]) == 2
    assert "expected socket://HOST:PORT" in capsys.readouterr().err
    assert main(["phantom-sim", "--pty", "--fault", "boom@1"]) == 2
    assert "bad fault 'boom@1'" in capsys.readouterr().err


def test_acquire_from_a_socket_phantom_with_a_json_protocol(tmp_path: Path, capsys) -> None:
    # A phantom on a plain socket:// URL is "real hardware" to the CLI: real time, no
    # --speed; the sim: tracker then watches the encoder read-back. The simulator runs its
    # moves 20 times faster so that this stays short.
    proto_file = tmp_path / "two.json"
    proto_file.write_text(json.dumps(TWO_POSES))
    sim = PhantomSimulator(speed=20.0, seed=4)
    host, port = sim.serve_tcp()
    url = f"socket://{host}:{port}"
    args = ["acquire", "--phantom", url, "--phantom-host", host, "--tracker", "sim:polaris-like",
            "--protocol", str(proto_file), "--out", str(tmp_path / "run"), "--quiet"]  # fmt: skip
    try:
        with SerialPhantom(url) as drv:
            drv.stop()  # left latched by an earlier session
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "phantom reports fault 1: stopped" in err and "--reset" in err
        assert main([*args, "--reset"]) == 0
        assert capsys.readouterr().out.startswith("completed: 2 of 2 poses")
    finally:
        sim.close()
    poses, frames = read_run(tmp_path / "run")
    assert poses.pose_id == ("A", "B")
    np.testing.assert_allclose(poses.achieved, [[2, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1]], atol=0.2)
    assert len(frames) >= 2 * 0.3 * 8


def test_geometry_files(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"home_height_mm": "tall"}')
    out = str(tmp_path / "o")
    args = ["acquire", "--phantom", "sim://", "--tracker", "sim:polaris-like",
            "--protocol", "daily-quick", "--out", out, "--speed", "max"]  # fmt: skip
    assert main([*args, "--geometry", str(bad)]) == 2
    assert f"{bad}: phantom geometry: home_height_mm must be a number" in capsys.readouterr().err
    # a smaller hexapod (30 mm stroke) cannot reach the protocol: refused before moving
    small = tmp_path / "small.json"
    small.write_text(json.dumps({"stroke_min_mm": 185.0, "stroke_max_mm": 205.0}))
    assert main([*args, "--geometry", str(small), "--quiet"]) == 1
    captured = capsys.readouterr()
    assert captured.out.startswith("failed: 0 of 25 poses")
    assert "refused before moving: pose 3 (CT03" in captured.err
    meta = json.loads((tmp_path / "o" / "acquisition.json").read_text())
    assert meta["phantom"]["geometry"]["stroke_max_mm"] == 205.0
