"""``import_frames`` dispatch and ``trackqa import-frames`` end to end (subprocess)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.importers import ImportFormatError, import_frames
from app.importers.csvfiles import read_frames_csv, write_frames_csv, write_poses_csv
from tests.importers.test_alignrt import alignrt_text

REPO = Path(__file__).resolve().parents[2]
PLUS_DIR = REPO / "tests" / "data" / "plus"


def trackqa(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]
        + [str(a) for a in args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_plus_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "frames.csv"
    src = PLUS_DIR / "SlidingProbeTrackingData.igs.mha"
    run = trackqa(
        "import-frames", "--format", "plus", src, "--transform", "ProbeToTracker", "--out", out
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == f"wrote 85 frames to {out} (0 invalid)"
    written = read_frames_csv(out)
    direct = import_frames("plus", src, transform="ProbeToTracker").frames
    np.testing.assert_allclose(written.t_s, direct.t_s, atol=1e-6)
    np.testing.assert_allclose(written.position_mm, direct.position_mm, atol=1e-6)
    np.testing.assert_allclose(written.quat_wxyz, direct.quat_wxyz, atol=1e-8)
    np.testing.assert_array_equal(written.device_frame, np.arange(85))


def test_invalid_frames_are_counted(tmp_path: Path) -> None:
    text = (PLUS_DIR / "Prostate10_tracker.igs.mha").read_bytes()
    for i in (1, 7):
        old = f"Seq_Frame000{i}_ToolToTrackerTransformStatus = OK".encode()
        text = text.replace(old, old.replace(b"OK", b"INVALID"))
    src = tmp_path / "p.igs.mha"
    src.write_bytes(text)
    run = trackqa("import-frames", "--format", "plus", src, "--out", tmp_path / "f.csv")
    assert run.returncode == 0, run.stderr
    assert "wrote 10 frames" in run.stdout and "(2 invalid)" in run.stdout
    assert read_frames_csv(tmp_path / "f.csv").valid.tolist() == [
        i not in (1, 7) for i in range(10)
    ]


def test_alignrt_with_mapping_warns_about_reflection(tmp_path: Path) -> None:
    t = np.arange(12) * 0.25
    d = np.tile([1.0, 2.0, 3.0, 0.1, 0.2, 0.3], (12, 1))
    src = tmp_path / "RealTimeDeltas_1.txt"
    src.write_text(alignrt_text(t, d, "cm", invalid_rows=(5,)))
    out = tmp_path / "f.csv"
    run = trackqa(
        "import-frames", "--format", "alignrt", src, "--mapping", "x=-LAT,y=LNG,z=VRT", "--out", out
    )
    assert run.returncode == 0, run.stderr
    assert "wrote 12 frames" in run.stdout and "(1 invalid)" in run.stdout
    assert "reflection" in run.stderr
    np.testing.assert_allclose(read_frames_csv(out).position_mm[0], [-3.0, 2.0, 1.0], atol=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--format", "plus", "{plus}", "--transform", "Nope"], "no transform named 'Nope'"),
        (["--format", "alignrt", "{plus}"], "not AlignRT deltas"),
        (["--format", "plus", "{missing}"], "no such file"),
        (["--format", "alignrt", "{plus}", "--mapping", "x=LAT"], "no source for y, z"),
    ],
)
def test_errors_are_one_line_without_traceback(
    tmp_path: Path, args: list[str], message: str
) -> None:
    values = {
        "plus": str(PLUS_DIR / "SlidingProbeTrackingData.igs.mha"),
        "missing": str(tmp_path / "nothing.mha"),
    }
    run = trackqa("import-frames", *[a.format(**values) for a in args], "--out", tmp_path / "f.csv")
    assert run.returncode == 2
    assert message in run.stderr
    assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "f.csv").exists()


def test_align_to_poses_recovers_and_applies_the_offset(tmp_path: Path) -> None:
    s = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=9)
    write_poses_csv(tmp_path / "poses.csv", s.poses)
    write_frames_csv(tmp_path / "raw.csv", s.frames.shifted(-6.5))
    out = tmp_path / "frames.csv"
    run = trackqa(
        "import-frames", "--format", "trackqa", tmp_path / "raw.csv",
        "--align-to", tmp_path / "poses.csv", "--out", out,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    found = float(run.stdout.split("time offset ")[1].split(" s")[0])
    assert abs(found - 6.5) < 0.03
    # the printed offset has 3 decimals
    np.testing.assert_allclose(read_frames_csv(out).t_s, s.frames.t_s - 6.5 + found, atol=6e-4)
    # the documented manual option
    run = trackqa(
        "import-frames", "--format", "trackqa", tmp_path / "raw.csv",
        "--time-offset", "6.5", "--out", out,
    )  # fmt: skip
    assert run.returncode == 0 and "times shifted by +6.500 s" in run.stdout
    np.testing.assert_allclose(read_frames_csv(out).t_s, s.frames.t_s, atol=1e-5)


def test_dispatch_errors() -> None:
    with pytest.raises(ImportFormatError, match="unknown format 'vicon'"):
        import_frames("vicon", b"x", name="f")
    with pytest.raises(ImportFormatError, match="f:1: not an NDI CSV export"):
        import_frames("ndi", b"x", name="f")  # a format now, with its own words
    with pytest.raises(ImportFormatError, match="--transform only applies to the plus format"):
        import_frames("alignrt", b"x", transform="A", name="f")
    with pytest.raises(ImportFormatError, match="column mapping only applies to the csv format"):
        import_frames("plus", b"x", columns="t=t", name="f")
    with pytest.raises(ImportFormatError, match="cannot read file"):
        import_frames("plus", Path("/nonexistent-dir/x.mha"))


@pytest.mark.parametrize("fmt", ["plus", "alignrt", "csv", "trackqa"])
def test_every_format_refuses_empty_and_binary_input(fmt: str) -> None:
    junk = bytes(np.random.default_rng(3).integers(0, 256, 2000, dtype=np.uint8))
    for data, expected in ((b"", "is empty"), (junk, "")):
        with pytest.raises(ImportFormatError) as exc:
            import_frames(fmt, data, name="in.dat")
        msg = str(exc.value)
        assert msg.startswith("in.dat") and expected in msg and "\n" not in msg


def test_trackqa_frames_round_trip(tmp_path: Path) -> None:
    s = simulate_session(get_protocol("daily-quick"), "hd-surface-like", seed=1)
    write_frames_csv(tmp_path / "f.csv", s.frames)
    res = import_frames("trackqa", tmp_path / "f.csv")
    assert len(res.frames) == len(s.frames)
    assert res.n_invalid == int((~s.frames.valid).sum())
    bad = (tmp_path / "f.csv").read_text().split("\n")
    bad[3] = bad[3].replace(",", ",zz", 1)
    with pytest.raises(ImportFormatError, match=r"^f2\.csv:4: "):
        import_frames("trackqa", "\n".join(bad), name="f2.csv")


def test_a_path_given_as_str_is_not_taken_for_content() -> None:
    path = str(PLUS_DIR / "Prostate10_tracker.igs.mha")
    with pytest.raises(ImportFormatError, match=r"is a file name; pass pathlib\.Path"):
        import_frames("plus", path)
    assert len(import_frames("plus", Path(path)).frames) == 10
