"""frames.csv read by Arrow a piece at a time: the exact reader's arrays and errors."""

from __future__ import annotations

import io

import numpy as np
import pytest

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.importers import csvfiles
from app.importers.csvfiles import (
    CsvFormatError,
    _parse_frames_exact,
    frames_csv_text,
    load_frames_csv,
)


@pytest.fixture(scope="module")
def text() -> str:
    s = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=3)
    body = frames_csv_text(s.frames)
    lines = body.split("\n")
    lines.insert(40, "")  # a blank line, which the row numbers count
    lines[50] = lines[50].split(",", 1)[0] + ",,,,,,,,0,7"  # an invalid frame, no values
    return "\n".join(lines)


def _same(a: csvfiles.FrameSet, b: csvfiles.FrameSet) -> None:
    for k in ("t_s", "position_mm", "quat_wxyz", "valid", "device_frame"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


@pytest.mark.parametrize("kind", ["bytes", "path", "file", "crlf"])
def test_pieces_give_the_exact_readers_arrays(
    monkeypatch: pytest.MonkeyPatch, tmp_path, text: str, kind: str
) -> None:
    monkeypatch.setattr(csvfiles, "ARROW_PIECE_BYTES", 997)  # many pieces, cut anywhere
    fast_used: list[bool] = []
    real = csvfiles._arrow_frames

    def spy(*args, **kw):  # type: ignore[no-untyped-def]
        out = real(*args, **kw)
        fast_used.append(True)
        return out

    monkeypatch.setattr(csvfiles, "_arrow_frames", spy)
    data = (text.replace("\n", "\r\n") if kind == "crlf" else text).encode()
    exact = _parse_frames_exact(data)
    assert not exact.valid[48] and np.isnan(exact.position_mm[48]).all()
    if kind in ("bytes", "crlf"):
        got = load_frames_csv(data)
    elif kind == "path":
        (tmp_path / "frames.csv").write_bytes(data)
        got = load_frames_csv(tmp_path / "frames.csv")
    else:
        got = load_frames_csv(io.BytesIO(data))
    _same(got, exact)
    assert fast_used == [True]


def test_a_problem_in_a_late_piece_is_named_by_its_row(
    monkeypatch: pytest.MonkeyPatch, text: str
) -> None:
    monkeypatch.setattr(csvfiles, "ARROW_PIECE_BYTES", 997)
    lines = text.split("\n")
    lines[300] = lines[300].replace(",1,", ",1e,", 1)
    with pytest.raises(CsvFormatError) as ei:
        load_frames_csv("\n".join(lines).encode(), "frames.csv")
    assert str(ei.value).startswith("frames.csv:301: "), ei.value


def test_a_lone_cr_in_the_header_line_is_left_to_the_exact_reader(text: str) -> None:
    """A CR alone ends a line, so the header is only what comes before it."""
    head, rest = text.split("\n", 1)
    data = (head + "\r0.0,1,2\n" + rest).encode()
    with pytest.raises(CsvFormatError) as ei:
        load_frames_csv(data, "frames.csv")
    assert str(ei.value).startswith("frames.csv:2: "), ei.value


def _piece_starts(data: bytes, piece: int) -> list[int]:
    """The 1-based file rows that begin a piece, as ``_pieces`` cuts ``data``."""
    starts, row = [], 2
    for chunk in csvfiles._pieces(data):
        starts.append(row)
        row += bytes(chunk).count(b"\n")
    return starts


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda f, prev: ",".join([prev[0], *f[1:]]), "duplicated timestamp"),
        (lambda f, prev: ",".join([str(float(prev[0]) - 0.5), *f[1:]]), "timestamps go back"),
        (lambda f, prev: ",".join([*f[:4], "2.0", *f[5:]]), "quaternion norm is"),
        (lambda f, prev: ",".join([f[0], "", *f[2:8], "1", *f[9:]]), "NaN or missing value"),
        (lambda f, prev: ",".join([f[0], *f[1:8], "0.5", *f[9:]]), "valid must be 0 or 1"),
    ],
)
def test_a_rule_broken_on_a_pieces_first_row_is_named(
    monkeypatch: pytest.MonkeyPatch, text: str, edit, problem: str
) -> None:  # type: ignore[no-untyped-def]
    """The rules are checked piece by piece: the step from the last row of one piece to
    the first of the next is checked too, and the exact reader names the row."""
    monkeypatch.setattr(csvfiles, "ARROW_PIECE_BYTES", 997)
    lines = text.split("\n")
    row = next(r for r in _piece_starts(text.encode(), 997) if r > 200)
    fields, prev = lines[row - 1].split(","), lines[row - 2].split(",")
    assert fields[8] == "1" and prev[0]  # a valid frame after a frame with a time
    lines[row - 1] = edit(fields, prev)
    with pytest.raises(CsvFormatError) as ei:
        load_frames_csv("\n".join(lines).encode(), "frames.csv")
    assert str(ei.value).startswith(f"frames.csv:{row}: {problem}"), ei.value


def test_arrays_made_again_when_later_rows_are_shorter(monkeypatch: pytest.MonkeyPatch) -> None:
    """The arrays are sized from the rows per byte so far: long rows first and short ones
    after make them grow, several times, and the rows already read are kept."""
    monkeypatch.setattr(csvfiles, "ARROW_PIECE_BYTES", 997)
    long = [
        f"{i * 0.01:.20f},{i:.20f},2.00000000000000000000,3.0000000000000000000,"
        "1.000000000000000000,0.0000000000000000,0.000000000000000000,0.00000000000000,1"
        for i in range(40)
    ]
    short = [f"{0.4 + i * 0.01:.2f},,,,,,,,0" for i in range(3000)]
    data = ("\n".join([",".join(csvfiles.FRAME_COLUMNS), *long, *short]) + "\n").encode()
    caps: list[int] = []
    real = csvfiles._FrameArrays._allocate

    def spy(self, cap: int, keep: int) -> None:  # type: ignore[no-untyped-def]
        caps.append(cap)
        real(self, cap, keep)

    monkeypatch.setattr(csvfiles._FrameArrays, "_allocate", spy)
    got = load_frames_csv(data)
    assert len(caps) > 3 and caps == sorted(caps), caps  # grown more than once
    _same(got, _parse_frames_exact(data))
    assert got.valid[:40].all() and not got.valid[40:].any() and len(got) == 3040
