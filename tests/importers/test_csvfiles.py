"""poses.csv / frames.csv: round trips and every bad input named by file and row."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.importers.csvfiles import (
    CsvFormatError,
    frames_csv_text,
    parse_frames_csv,
    parse_poses_csv,
    poses_csv_text,
    read_frames_csv,
    read_poses_csv,
    write_frames_csv,
    write_poses_csv,
)

FRAMES_HEADER = "t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz,valid"
POSES_HEADER = "pose_id,phase,lr_mm,si_mm,ap_mm,pitch_deg,roll_deg,yaw_deg,t_start_s,t_end_s"


@pytest.fixture(scope="module")
def session():
    return simulate_session(get_protocol("daily-quick"), "hd-surface-like", seed=5)


def test_round_trip_through_files(tmp_path, session):
    write_poses_csv(tmp_path / "poses.csv", session.poses)
    write_frames_csv(tmp_path / "frames.csv", session.frames)
    poses = read_poses_csv(tmp_path / "poses.csv")
    frames = read_frames_csv(str(tmp_path / "frames.csv"))
    assert poses.pose_id == session.poses.pose_id
    assert poses.phase == session.poses.phase
    np.testing.assert_array_equal(poses.intended, session.poses.intended)
    np.testing.assert_array_equal(poses.achieved, session.poses.achieved)
    np.testing.assert_array_equal(poses.t_start_s, session.poses.t_start_s)
    assert poses.extra["rows"][0] == 2 and poses.extra["source"] == "poses.csv"
    np.testing.assert_array_equal(frames.valid, session.frames.valid)
    assert (~frames.valid).sum() > 0  # dropouts survive as invalid rows, not dropped
    ok = frames.valid
    np.testing.assert_allclose(frames.position_mm[ok], session.frames.position_mm[ok], atol=1e-6)
    np.testing.assert_allclose(frames.quat_wxyz[ok], session.frames.quat_wxyz[ok], atol=1e-9)
    np.testing.assert_array_equal(frames.device_frame, session.frames.device_frame)
    assert np.isnan(frames.position_mm[~ok]).all()


def test_text_and_bytes_variants(session):
    text = frames_csv_text(session.frames)
    a = parse_frames_csv(text)
    b = parse_frames_csv(text.replace("\n", "\r\n").encode())
    c = read_frames_csv(text)  # a str with newlines is CSV text
    np.testing.assert_array_equal(a.t_s, b.t_s)
    np.testing.assert_array_equal(a.t_s, c.t_s)
    p = parse_poses_csv(poses_csv_text(session.poses).encode(), name="upload.csv")
    assert p.extra["source"] == "upload.csv" and len(p) == len(session.poses)


def test_empty_fields_in_invalid_frames_are_nan():
    text = f"{FRAMES_HEADER}\n0.0,1,2,3,1,0,0,0,1\n0.1,,,,,,,,0\n0.2,1,2,3,1,0,0,0,1\n"
    f = parse_frames_csv(text)
    assert f.valid.tolist() == [True, False, True]
    assert np.isnan(f.position_mm[1]).all()


def _frames(rows: list[str], header: str = FRAMES_HEADER) -> str:
    return header + "\n" + "\n".join(rows) + "\n"


GOOD = "0.0,1,2,3,1,0,0,0,1"


def _assert_one_line_error(parse, text, name, row, fragment):
    """``parse`` refuses ``text`` with one line that names the file and the row."""
    with pytest.raises(CsvFormatError) as ei:
        parse(text, name=name)
    msg = str(ei.value)
    assert msg.startswith(f"{name}:{row}: "), msg
    assert fragment in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    ("text", "row", "fragment"),
    [
        ("", 1, "empty file"),
        ("t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz\n0,1,2,3,1,0,0,0\n", 1, "missing column 'valid'"),
        (FRAMES_HEADER + "\n", 2, "no frames"),
        (_frames([GOOD, "0.1,1,abc,3,1,0,0,0,1"]), 3, "'abc' is not a number"),
        (_frames([GOOD, "0.1,1,2,3,1,0,0,0,1", "0.05,1,2,3,1,0,0,0,1"]), 4, "backwards"),
        (_frames([GOOD, "0.0,1,2,3,1,0,0,0,1"]), 3, "duplicated timestamp"),
        (_frames([GOOD, "0.1,nan,2,3,1,0,0,0,1"]), 3, "NaN or missing value in a frame marked"),
        (_frames([GOOD, "0.1,1,2,3,1,0,0,0,2"]), 3, "valid must be 0 or 1"),
        (_frames([GOOD, "0.1,1,2,3,1,0,0,0,0.5"]), 3, "valid must be 0 or 1"),
        (FRAMES_HEADER + "\n" + GOOD + "\n0.1,1,2,3,1,0", 3, "truncated last line"),
        (_frames([GOOD, "0.1,1,2,3,1,0,0,0,1,7"]), 3, "10 fields, expected 9"),
        (_frames([GOOD, "0.1,1,2,3,2,0,0,0,1"]), 3, "quaternion norm"),
        (_frames([GOOD, "nan,1,2,3,1,0,0,0,1"]), 3, "every frame needs a time"),
        (_frames([GOOD], FRAMES_HEADER + ",colour"), 1, "unknown column 'colour'"),
    ],
)
def test_frames_errors(text, row, fragment):
    _assert_one_line_error(parse_frames_csv, text, "frames.csv", row, fragment)


def test_row_numbers_survive_blank_lines():
    text = FRAMES_HEADER + "\n" + GOOD + "\n\n0.1,1,2,x,1,0,0,0,1\n"
    with pytest.raises(CsvFormatError, match=r"^frames\.csv:4: "):
        parse_frames_csv(text)


def _poses(rows: list[str], header: str = POSES_HEADER) -> str:
    return header + "\n" + "\n".join(rows) + "\n"


P1 = "CT01,calibration-translation,0,0,0,0,0,0,1,2"
P2 = "CT02,calibration-translation,7.5,0,0,0,0,0,3,4"


@pytest.mark.parametrize(
    ("text", "row", "fragment"),
    [
        ("", 1, "empty file"),
        (POSES_HEADER.replace(",yaw_deg", "") + "\n", 1, "missing column 'yaw_deg'"),
        (POSES_HEADER + "\n", 2, "no poses"),
        (_poses([P1, "CT02,calibration-translation,x,0,0,0,0,0,3,4"]), 3, "'x' is not a number"),
        (_poses([P1, "CT01,calibration-translation,1,0,0,0,0,0,3,4"]), 3, "duplicated pose_id"),
        (_poses([P1, "CT02,warmup,1,0,0,0,0,0,3,4"]), 3, "unknown phase 'warmup'"),
        (_poses([P1, "CT02,calibration-translation,1,0,0,0,0,0,4,3"]), 3, "not after t_start_s"),
        (_poses([P2, "CT03,calibration-translation,1,0,0,0,0,0,1,2"]), 3, "time order"),
        (POSES_HEADER + "\n" + P1 + "\nCT02,calibration-translation,1,0", 3, "truncated"),
        (_poses([P1], POSES_HEADER + ",achieved_lr_mm"), 1, "missing column 'achieved_si_mm'"),
    ],
)
def test_poses_errors(text, row, fragment):
    _assert_one_line_error(parse_poses_csv, text, "poses.csv", row, fragment)


def test_missing_file_is_a_one_line_error(tmp_path):
    with pytest.raises(CsvFormatError, match=r"^nope\.csv: file not found$"):
        read_frames_csv(tmp_path / "nope.csv")


def test_achieved_not_measured_round_trips_as_nan(tmp_path, session):
    import dataclasses

    ach = session.poses.achieved.copy()
    ach[3] = np.nan
    poses = dataclasses.replace(session.poses, achieved=ach)
    write_poses_csv(tmp_path / "p.csv", poses)
    back = read_poses_csv(tmp_path / "p.csv")
    assert np.isnan(back.achieved[3]).all()
    np.testing.assert_array_equal(back.achieved[4], ach[4])
    text = (tmp_path / "p.csv").read_text().splitlines()
    cells = text[4].split(",")  # line 5 of the file: pose 3
    assert cells[-6:] == [""] * 6
    cells[-1] = "0.1"  # one of six achieved values on a "not measured" row
    bad = "\n".join([*text[:4], ",".join(cells), *text[5:]]) + "\n"
    with pytest.raises(CsvFormatError, match=r"^poses\.csv:5: achieved pose is partly missing"):
        parse_poses_csv(bad)


def test_columns_by_name_in_any_order_with_provenance():
    text = (
        "\ufeffvalid, qw,qx,qy,qz,t_s,x_mm,y_mm,z_mm,device_frame,host_time_s\n"
        "1,1,0,0,0,0.5,1,2,3,17,100.25\n"
        "0,nan,nan,nan,nan,0.75,nan,nan,nan,18,100.5\n"
    )
    f = parse_frames_csv(text)
    assert f.t_s.tolist() == [0.5, 0.75] and f.valid.tolist() == [True, False]
    assert f.position_mm[0].tolist() == [1.0, 2.0, 3.0]
    assert f.device_frame.tolist() == [17.0, 18.0] and f.host_time_s.tolist() == [100.25, 100.5]


def test_without_provenance_the_same_frames_and_the_same_checks(tmp_path, session):
    """``provenance=False`` (what ``trackqa analyze`` reads) keeps every frame column as
    read with it, drops only the provenance columns, and still refuses a bad one with
    the same message, on the fast path and on the exact one (a file Arrow declines)."""
    path = tmp_path / "frames.csv"
    write_frames_csv(path, session.frames)
    full = read_frames_csv(path)
    lean = read_frames_csv(path, provenance=False)
    assert full.device_frame is not None and lean.device_frame is None
    assert lean.host_time_s is None
    for k in ("t_s", "position_mm", "quat_wxyz", "valid"):
        np.testing.assert_array_equal(getattr(lean, k), getattr(full, k))
    text = path.read_text().splitlines()
    assert text[0].endswith(",device_frame")
    row = text[3].split(",")
    row[-1] = "frame7"  # not a number, in a column the analysis never reads
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([*text[:3], ",".join(row), *text[4:]]) + "\n")
    with pytest.raises(CsvFormatError) as kept:
        read_frames_csv(bad)
    with pytest.raises(CsvFormatError) as lean_error:
        read_frames_csv(bad, provenance=False)
    assert str(lean_error.value) == str(kept.value)
    assert str(kept.value).startswith("bad.csv:4: ")
    # old Mac line ends: Arrow declines them, the exact reader reads them
    mac = ("\r".join(text[:20]) + "\r").encode()
    assert read_frames_csv(mac).device_frame is not None
    exact = read_frames_csv(mac, provenance=False)
    assert exact.device_frame is None and len(exact) == 19
    np.testing.assert_array_equal(exact.t_s, full.t_s[:19])


def test_errors_print_plain_numbers_not_numpy_reprs(tmp_path):
    """Messages said ``np.float64(2.0)`` (numpy 2's repr); they say ``2.0``."""
    cases = [
        (_frames([GOOD, "0.1,1,2,3,1,0,0,0,2"]), "got 2.0"),
        (_frames([GOOD, "0.0,1,2,3,1,0,0,0,1"]), "t_s 0.0 after 0.0"),
        (_frames([GOOD, "nan,1,2,3,1,0,0,0,1"]), "t_s is nan"),
    ]
    for text, expected in cases:
        path = tmp_path / "f.csv"
        path.write_text(text)
        with pytest.raises(CsvFormatError) as ei:
            read_frames_csv(path)
        assert expected in str(ei.value) and "np." not in str(ei.value)


def test_frames_from_a_pipe_are_the_frames_from_its_bytes(session) -> None:
    """An unseekable stream (a pipe, ``sys.stdin.buffer``) is read once and parsed as
    bytes; it raised ``OSError: Illegal seek``."""
    import os
    import threading

    from app.importers.csvfiles import load_frames_csv

    data = frames_csv_text(session.frames).encode()
    r, w = os.pipe()

    def write() -> None:
        with os.fdopen(w, "wb") as out:
            out.write(data)

    writer = threading.Thread(target=write)
    writer.start()
    with os.fdopen(r, "rb") as pipe:
        assert not pipe.seekable()
        got = load_frames_csv(pipe, name="stdin")
    writer.join()
    want = load_frames_csv(data)
    for k in ("t_s", "position_mm", "quat_wxyz", "valid", "device_frame"):
        np.testing.assert_array_equal(getattr(got, k), getattr(want, k))


def test_frame_status_column_round_trips_and_is_checked() -> None:
    import dataclasses

    from app.importers import ImportFormatError
    from app.importers.csvfiles import frames_csv_text, parse_frames_csv, read_frames_csv

    head = "t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz,valid,host_time_s,device_frame,frame_status\n"
    rows = [
        "0.0,1,2,3,1,0,0,0,1,0.0,100,0",
        "0.1,1,2,3,1,0,0,0,0,0.1,101,3",
        "0.2,,,,,,,,0,0.2,102,1",
    ]
    text = head + "\n".join(rows) + "\n"
    for frames in (parse_frames_csv(text), read_frames_csv(text.encode())):  # exact, fast
        assert frames.frame_status is not None
        assert frames.frame_status.tolist() == [0.0, 3.0, 1.0]
        assert frames.valid.tolist() == [True, False, False]
    back = parse_frames_csv(frames_csv_text(frames))
    assert back.frame_status is not None and back.frame_status.tolist() == [0.0, 3.0, 1.0]
    no_status = dataclasses.replace(frames, frame_status=None)
    assert "frame_status" not in frames_csv_text(no_status).partition("\n")[0]
    for bad, problem in (
        (rows[1].replace(",3", ",9"), "frame_status 9.0 is not a code"),
        (
            rows[1].replace(",0,0.1", ",1,0.1"),
            "a frame marked valid has frame_status out_of_volume",
        ),
    ):
        for reader in (parse_frames_csv, lambda t: read_frames_csv(t.encode())):
            with pytest.raises(ImportFormatError, match=problem) as info:
                reader(head + rows[0] + "\n" + bad + "\n")
            assert str(info.value).startswith("frames.csv:3: ")
