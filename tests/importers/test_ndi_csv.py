"""NDI Track / NDI sample-application CSV exports: frames, reasons, tools, and errors that
name the file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.core.vocab import FRAME_STATUSES
from app.importers import ImportFormatError, import_frames
from app.importers.csvfiles import frames_csv_text, parse_frames_csv

HEADER = "Frame#,PortHandle,Face#,Status,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,PortStatus,Tx,Ty,Tz\n"
ROWS = [
    "1000,0A,0,OK,1,0,0,0,10.5,-20.25,-1500,0.12,00000031,1,2,3",
    "1000,0B,0,OK,0.5,0.5,-0.5,0.5,0,0,-1800,0.1,00000031,,,",
    "1001,0A,0,OK,0.7071068,0.7071068,0,0,10.6,-20.25,-1500,0.12,00000071,1,2,3",
    "1002,0A,0,Partially Out of Volume,1,0,0,0,10.7,-20.25,-1500,0.12,000000B1,,,",
    "1003,0A,0,Missing,,,,,,,,,00000031,,,",
    "1005,0A,0,Out of Volume,1,0,0,0,10.9,-20.25,-1500,0.12,00000031,,,",
    "1006,0A,0,OK,1,0,0,0,11.0,-20.25,-1500,0.13,,,,",
]


def _text(*rows: str, header: str = HEADER) -> str:
    return header + "".join(r + "\n" for r in rows)


def test_an_export_with_two_tools_reads_the_one_asked_for() -> None:
    res = import_frames("ndi", _text(*ROWS), transform="0a", name="track.csv")
    f = res.frames
    assert f.device_frame is not None and f.frame_status is not None
    np.testing.assert_array_equal(f.device_frame, [1000, 1001, 1002, 1003, 1005, 1006])
    np.testing.assert_allclose(f.t_s, (f.device_frame - 1000) / 60.0)  # from frame numbers
    statuses = [FRAME_STATUSES[int(c)] for c in f.frame_status]
    # port status 0x71 makes an "OK" row out of volume; 0xB1 partially in volume
    assert statuses == [
        "ok",
        "out_of_volume",
        "partially_in_volume",
        "missing",
        "out_of_volume",
        "ok",
    ]
    assert f.valid.tolist() == [True, False, False, False, False, True]
    assert res.n_invalid == 4
    np.testing.assert_array_equal(f.position_mm[0], [10.5, -20.25, -1500.0])  # the first Tx
    np.testing.assert_array_equal(f.quat_wxyz[1], [0.7071068, 0.7071068, 0, 0])
    assert np.isnan(f.position_mm[3]).all()  # missing: no pose
    assert np.isfinite(f.position_mm[1]).all()  # out of volume: the pose is kept
    assert res.meta["tool"] == "0A"
    assert res.warnings == ("1 camera frame(s) between the first and last are not in the file",)
    other = import_frames("ndi", _text(*ROWS), transform="0B").frames
    assert len(other) == 1 and other.valid.all()


def test_the_frames_survive_frames_csv_with_their_reasons() -> None:
    f = import_frames("ndi", _text(*ROWS), transform="0A").frames
    back = parse_frames_csv(frames_csv_text(f))
    assert back.frame_status is not None and f.frame_status is not None
    np.testing.assert_array_equal(back.frame_status, f.frame_status)
    np.testing.assert_array_equal(back.valid, f.valid)


def test_from_a_file_through_the_cli(tmp_path: Path) -> None:
    from app.cli import main

    src = tmp_path / "export.csv"
    src.write_text(_text(*(r for r in ROWS if ",0B," not in r)))
    out = tmp_path / "frames.csv"
    assert main(["import-frames", "--format", "ndi", str(src), "--out", str(out)]) == 0
    back = parse_frames_csv(out.read_text())
    assert len(back) == 6 and int(back.valid.sum()) == 2


@pytest.mark.parametrize(
    ("text", "where", "problem"),
    [
        (_text(*ROWS), "x.csv", "holds tools 0A, 0B: pick one"),
        (_text(header="Frame,Tool,X\n"), "x.csv:1", "no column porthandle"),
        (_text("1000,0A,0,OK,1,0,0,0,1,2"), "x.csv:2", "10 fields, the header has 16"),
        (_text("10x0,0A,0,OK,1,0,0,0,1,2,3,0.1,31,,,"), "x.csv:2", "Frame# '10x0'"),
        (_text("1000,ZZ,0,OK,1,0,0,0,1,2,3,0.1,31,,,"), "x.csv:2", "PortHandle 'ZZ'"),
        (_text("1000,0A,0,Sleepy,1,0,0,0,1,2,3,0.1,31,,,"), "x.csv:2", "status 'Sleepy'"),
        (_text("1000,0A,0,OK,1,0,0,0,1,2,abc,0.1,31,,,"), "x.csv:2", "TZ 'abc' is not a number"),
        (_text("1000,0A,0,OK,1,0,0,0,1,2,inf,0.1,31,,,"), "x.csv:2", "TZ is 'inf'"),
        (_text("1000,0A,0,OK,,,,,,,,,31,,,"), "x.csv:2", "status OK has no pose"),
        (_text("1000,0A,0,OK,2,0,0,0,1,2,3,0.1,31,,,"), "x.csv:2", "quaternion norm is 2"),
        (_text("1000,0A,0,OK,1,0,0,0,1,2,3,-1,31,,,"), "x.csv:2", "not an RMS"),
        (_text("1000,0A,0,OK,1,0,0,0,1,2,3,0.1,zz,,,"), "x.csv:2", "PortStatus 'zz'"),
        (_text(ROWS[0], ROWS[0]), "x.csv:3", "frame 1000 of tool 0A again"),
        (_text(ROWS[2], ROWS[0]), "x.csv:3", "go backwards: 1000 after 1001"),
        (_text("99999999999,0A,0,OK,1,0,0,0,1,2,3,0.1,31,,,"), "x.csv:2", "0..2^32-1"),
        (_text("1000,0A,0,OK,1,0,0,0,1,2,3,0.1," + "3" * 300 + ",,,"), "x.csv:2", "longer than"),
        (HEADER, "x.csv", "no frame rows"),
        ("\n\n", "x.csv", "file is empty"),
        ("Frame#,PortHandle\x00\n", "x.csv:1", "NUL byte"),
    ],
)
def test_malformed_exports_are_refused_naming_file_and_line(
    text: str, where: str, problem: str
) -> None:
    with pytest.raises(ImportFormatError) as info:
        import_frames("ndi", text, name="x.csv")
    assert str(info.value).startswith(f"{where}: "), str(info.value)
    assert problem in str(info.value)


def test_a_tool_that_is_not_in_the_file_and_a_bad_tool_name() -> None:
    with pytest.raises(ImportFormatError, match="no row of tool 0C"):
        import_frames("ndi", _text(*ROWS), transform="0C", name="x.csv")
    with pytest.raises(ImportFormatError, match="is not a port handle"):
        import_frames("ndi", _text(*ROWS), transform="probe", name="x.csv")
    with pytest.raises(ImportFormatError, match="axis mapping does not apply"):
        import_frames("ndi", _text(*ROWS), mapping="x=X,y=Y,z=Z", name="x.csv")
