"""A whole session against ``trackqa ndi-sim``, and the same seeds through ``sim:``.

``trackqa ndi-sim`` runs as its own process, serving the emulated Vega and the simulated
phantom its tool is on. Both run :data:`SPEED` times faster than real time, so that a
32-minute protocol takes under two: the camera then makes 1,200 frames a wall second, and
the host fetches the share that its polls keep up with (a third through ``trackqa
acquire``, a tenth beside a worker's database writes, on a 2-core machine shared with
other work; the source counts the rest, which the frame numbers say were made). So the
comparison analyses with a low ``min_valid_fraction``: availability here measures the
accelerated host, not the tracker; everything else is compared as measured.
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from app.cli import main
from app.core.data import FrameSet, PoseTable
from app.core.vocab import AXES
from app.importers.csvfiles import read_frames_csv, read_poses_csv
from app.qa import TrackingQA

SPEED = 20.0
TRACKER_SEED = 8
PHANTOM_SEED = 3
ROM = b"NDI\x00" + bytes(range(120))
#: the analysis of an accelerated run: see the module docstring
MIN_VALID_FRACTION = 0.02
CLI = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


@contextlib.contextmanager
def ndi_sim(*args: str, cwd: Path) -> Iterator[tuple[str, str]]:
    """``trackqa ndi-sim`` in its own process: (tracker URL, phantom URL)."""
    proc = subprocess.Popen(
        [*CLI, "ndi-sim", "--speed", str(SPEED), "--seed", str(TRACKER_SEED),
         "--phantom-seed", str(PHANTOM_SEED), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        tracker, phantom = proc.stdout.readline().strip(), proc.stdout.readline().strip()
        assert tracker.startswith("ndi:") and phantom, proc.stderr.read() if proc.stderr else ""
        yield tracker, phantom
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def reference_document(tmp: Path, protocol: str = "paper-2016") -> dict[str, Any]:
    """The same seeds through ``sim:polaris-like`` and the simulated phantom (virtual time)."""
    out = tmp / "sim-reference"
    code = main(
        ["acquire", "--phantom", f"sim://?seed={PHANTOM_SEED}", "--tracker", "sim:polaris-like",
         "--seed", str(TRACKER_SEED), "--protocol", protocol, "--speed", "max", "--quiet",
         "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    return analyse(read_poses_csv(out / "poses.csv"), read_frames_csv(out / "frames.csv"))


def analyse(poses: PoseTable, frames: FrameSet) -> dict[str, Any]:
    qa = TrackingQA(poses, frames)
    return qa.analyze(profile="srs", min_valid_fraction=MIN_VALID_FRACTION).to_dict()


def max_rmse(doc: dict[str, Any]) -> np.ndarray:
    return np.array([doc["evaluation"]["max_rmse"][k] for k in AXES])


def assert_matches_reference(doc: dict[str, Any], ref: dict[str, Any]) -> None:
    """The emulated run's result is the ``sim:`` run's, within the noise."""
    timing = doc["timing"]
    # t_s comes from the frame numbers: no clock offset between phantom and tracker but
    # the transport's few milliseconds of wall time (a move command, the first replies),
    # SPEED times longer on the emulator's clock
    assert timing["reliable"] and abs(timing["estimated_offset_s"]) < 0.25, timing
    assert doc["verdict"]["status"] == ref["verdict"]["status"] == "ok", doc["verdict"]
    got, want = max_rmse(doc), max_rmse(ref)
    tol = np.array([0.12] * 3 + [0.03] * 3)
    assert np.all(np.abs(got - want) <= tol), (got, want)
    cal, rcal = doc["calibration"], ref["calibration"]
    r_err = Rotation.from_matrix(cal["R_HA"]) * Rotation.from_matrix(rcal["R_HA"]).inv()
    assert np.degrees(r_err.magnitude()) < 0.3
    np.testing.assert_allclose(cal["delta_HN_mm"], rcal["delta_HN_mm"], atol=1.5)
    assert doc["evaluation"]["untracked"] == ref["evaluation"]["untracked"] == []


def write_rom(directory: Path) -> Path:
    path = directory / "probe.rom"
    path.write_bytes(ROM)
    return path
