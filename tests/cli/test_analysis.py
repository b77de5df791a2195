"""``trackqa simulate / analyze / demo`` through the real command-line entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.cli import main
from tests.recordings import simulate_recording


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate_recording(out, seed=3)
    return out


def test_simulate_writes_the_three_files(session_dir):
    assert (
        (session_dir / "poses.csv")
        .read_text()
        .startswith("pose_id,phase,lr_mm,si_mm,ap_mm,pitch_deg,roll_deg,yaw_deg,t_start_s,t_end_s")
    )
    assert (
        (session_dir / "frames.csv").read_text().startswith("t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz,valid")
    )
    truth = json.loads((session_dir / "truth.json").read_text())
    assert truth["preset"]["name"] == "polaris-like" and "R_AH" in truth["extrinsics"]


def test_analyze_json_recovers_the_hidden_truth(session_dir, capsys):
    capsys.readouterr()
    rc = main(["analyze", str(session_dir / "poses.csv"), str(session_dir / "frames.csv"),
               "--json", "--reference", "achieved"])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    truth = json.loads((session_dir / "truth.json").read_text())["extrinsics"]
    R_err = Rotation.from_matrix(doc["calibration"]["R_HA"]) * Rotation.from_matrix(truth["R_AH"])
    assert np.rad2deg(R_err.magnitude()) < 0.1
    assert (
        np.linalg.norm(np.subtract(doc["calibration"]["delta_HN_mm"], truth["delta_HN_mm"])) < 1.0
    )
    assert doc["verdict"]["status"] in ("ok", "tolerance", "action")
    assert doc["verdict"]["status"] == "ok"  # Polaris-like noise is far inside srs limits
    assert all(p["tracked"] for p in doc["evaluation"]["poses"])


def test_analyze_report_and_options(session_dir, capsys):
    capsys.readouterr()
    rc = main(["analyze", str(session_dir / "poses.csv"), str(session_dir / "frames.csv"),
               "--profile", "conventional", "--method", "sequential",
               "--min-valid-fraction", "0.5"])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0
    assert "Calibration (sequential" in out and "Verdict (conventional v2" in out


def test_time_offset_auto_reports_what_it_found(tmp_path, session_dir, capsys):
    """Frames written 4 s late; auto alignment finds about -4 s and the analysis succeeds."""
    from app.importers.csvfiles import read_frames_csv, write_frames_csv

    frames = read_frames_csv(session_dir / "frames.csv")
    write_frames_csv(tmp_path / "late.csv", frames.shifted(4.0))
    capsys.readouterr()
    rc = main(["analyze", str(session_dir / "poses.csv"), str(tmp_path / "late.csv"),
               "--time-offset", "auto", "--json"])  # fmt: skip
    cap = capsys.readouterr()
    assert rc == 0
    doc = json.loads(cap.out)
    assert doc["time_offset_s"] == pytest.approx(-4.0, abs=0.2)
    assert "time offset found:" in cap.err


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_bad_inputs_give_one_line_and_exit_2(tmp_path, session_dir, capsys):
    poses = session_dir / "poses.csv"
    frames = session_dir / "frames.csv"
    lines = frames.read_text().splitlines()
    bad_number = lines[5].replace(lines[5].split(",")[1], "abc", 1)

    def frames_file(name: str, rows: list[str]) -> Path:
        return _write(tmp_path / name, "\n".join(rows) + "\n")

    cases = {
        "missing column": (
            poses,
            _write(tmp_path / "a.csv", lines[0].replace(",qw", "") + "\n"),
            "a.csv:1: missing column 'qw'",
        ),
        "text in number": (
            poses,
            frames_file("b.csv", [*lines[:5], bad_number, *lines[6:]]),
            "b.csv:6: ",
        ),
        "empty file": (poses, _write(tmp_path / "c.csv", ""), "c.csv:1: empty file"),
        "unsorted": (
            poses,
            frames_file("d.csv", [*lines[:3], lines[4], lines[3], *lines[5:]]),
            "d.csv:5: timestamps go backwards",
        ),
        "duplicated": (
            poses,
            frames_file("e.csv", [*lines[:4], lines[3], *lines[4:]]),
            "e.csv:5: duplicated timestamp",
        ),
        "no frames for a pose": (poses, frames_file("f.csv", lines[:200]), "poses.csv:"),
        "missing file": (tmp_path / "nope.csv", frames, "nope.csv: file not found"),
    }
    for what, (p, f, expected) in cases.items():
        capsys.readouterr()
        rc = main(["analyze", str(p), str(f)])
        err = capsys.readouterr().err
        assert rc == 2, what
        assert expected in err, (what, err)
        assert err.count("\n") == 1 and "Traceback" not in err, (what, err)
    # The pose-without-frames message names the pose and its row in poses.csv.
    capsys.readouterr()
    main(["analyze", str(poses), str(tmp_path / "f.csv")])
    err = capsys.readouterr().err
    assert "have no frames in their dwell windows" in err and "poses.csv:" in err


def test_bad_options_exit_2(session_dir, capsys):
    base = ["analyze", str(session_dir / "poses.csv"), str(session_dir / "frames.csv")]
    for extra, expected in (
        (["--profile", "lenient"], "unknown tolerance profile 'lenient'"),
        (["--time-offset", "soon"], "--time-offset 'soon'"),
        (["--min-valid-fraction", "2"], "between 0 and 1"),
    ):
        capsys.readouterr()
        assert main(base + extra) == 2
        assert expected in capsys.readouterr().err


def test_demo_and_console_script():
    """The installed console script, in a fresh process: demo prints a report and verdict."""
    exe = Path(sys.executable).with_name("trackqa")
    out = subprocess.run(
        [str(exe), "demo", "--protocol", "daily-quick", "--tracker", "polaris-like"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    assert "RMSE per position" in out.stdout and "Verdict (srs v2" in out.stdout
    assert "hidden truth" in out.stdout


def test_simulate_a_user_protocol(tmp_path, capsys):
    from app.core.protocols import get_protocol

    data = get_protocol("daily-quick").to_dict() | {"name": "my-check", "dwell_s": 2.0}
    data["builtin"] = False
    proto = _write(
        tmp_path / "mine.json", json.dumps({k: v for k, v in data.items() if k != "builtin"})
    )
    assert main(["simulate", "--protocol", str(proto), "--seed", "1", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "truth.json").read_text())["protocol"]["name"] == "my-check"
    capsys.readouterr()
    _write(tmp_path / "broken.json", "{")
    assert (
        main(["simulate", "--protocol", str(tmp_path / "broken.json"), "--out", str(tmp_path)]) == 2
    )
    assert "broken.json:1: not JSON" in capsys.readouterr().err


def test_the_cli_switches_numpy_hugepage_advice_off_unless_the_user_chose(monkeypatch) -> None:
    from numpy._core.multiarray import _get_madvise_hugepage, _set_madvise_hugepage

    from app.cli import fresh_memory_without_hugepage_advice

    before = _set_madvise_hugepage(True)
    try:
        monkeypatch.setenv("NUMPY_MADVISE_HUGEPAGE", "1")
        assert fresh_memory_without_hugepage_advice() is False
        assert _get_madvise_hugepage() is True  # the user's choice stands
        monkeypatch.delenv("NUMPY_MADVISE_HUGEPAGE")
        assert fresh_memory_without_hugepage_advice() is True
        assert _get_madvise_hugepage() is False
    finally:
        _set_madvise_hugepage(before)


FAULTS_CHILD = r"""
import resource, sys
import numpy as np
from app.cli import freed_memory_kept_for_reuse, fresh_memory_without_hugepage_advice
fresh_memory_without_hugepage_advice()  # as the CLI: pages of 4 KiB, counted one by one
print(freed_memory_kept_for_reuse())
def cycle():  # two 12 MB arrays made and dropped, as an analysis's temporaries are
    a = np.ones(1_500_000); b = np.ones(1_500_000); del a, b
cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    cycle()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_an_analysis_keeps_freed_blocks_for_the_next_unless_the_user_chose(tmp_path) -> None:
    """glibc maps a block of a size just freed afresh, and faults its pages in again, each
    time; with the one-shot thresholds the second cycle reuses the first's memory. Page
    faults are counted in real child processes (a count, not a speed)."""
    import os
    import subprocess
    import sys

    def child(**env: str) -> tuple[str, int]:
        e = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")} | env
        out = subprocess.run(
            [sys.executable, "-c", FAULTS_CHILD], env=e, capture_output=True, text=True, check=True
        ).stdout.split()
        return out[0], int(out[1])

    chose, faults_chosen = child(MALLOC_TRIM_THRESHOLD_=str(128 * 1024))
    assert chose == "False"  # the user's setting stands
    kept, faults_kept = child()
    assert kept == "True"
    pages = 10 * 2 * 12_000_000 // 4096
    assert faults_chosen > pages / 2, faults_chosen  # glibc maps each cycle afresh
    assert faults_kept < pages / 20, (faults_kept, faults_chosen)
