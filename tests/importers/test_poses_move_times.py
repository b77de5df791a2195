"""poses.csv's optional move-time columns: a runner's record round-trips bit-exactly into
the ``PoseTable.extra`` a stored session gives, and every hostile value is named by row."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.clock import SimClock
from app.core.protocols import get_protocol
from app.hardware.phantom import open_phantom
from app.hardware.runner import TrajectoryRunner
from app.hardware.trackers import open_tracker
from app.importers.csvfiles import CsvFormatError, parse_poses_csv, poses_csv_text

HEADER = "pose_id,phase,lr_mm,si_mm,ap_mm,pitch_deg,roll_deg,yaw_deg,t_start_s,t_end_s"
MOVES = ",dwell_end,t_move_s,t_settled_s"
#: dwell windows [2, 4] and [6, 8]; the second move runs from 4.5 s to 5.5 s
P1 = "A,evaluation,0,0,0,0,0,0,2,4,fixed,0.25,1.5"
P2 = "B,evaluation,5,0,0,0,0,0,6,8,{end},{move},{settled}"


def _two(end: str = "target", move: str = "4.5", settled: str = "5.5") -> str:
    return f"{HEADER}{MOVES}\n{P1}\n{P2.format(end=end, move=move, settled=settled)}\n"


@pytest.fixture(scope="module")
def recorded():
    """A real run: the simulated phantom behind its socket, driven by the serial driver."""
    clock = SimClock()
    phantom = open_phantom("sim://?seed=2", clock=clock)
    try:
        tracker = open_tracker("sim:polaris-like", phantom=phantom, clock=clock, seed=2)
        res = TrajectoryRunner(phantom, tracker, get_protocol("daily-quick"), clock=clock).run()
    finally:
        phantom.close()
    assert res.status == "completed"
    return res.poses


def test_a_runner_record_round_trips_bit_exactly(recorded) -> None:
    text = poses_csv_text(recorded)
    assert text.splitlines()[0].endswith(",achieved_yaw_deg,dwell_end,t_move_s,t_settled_s")
    back = parse_poses_csv(text)
    assert back.extra["dwell_end"] == recorded.extra["dwell_end"]
    assert set(back.extra["dwell_end"]) == {"fixed"}
    for key in ("t_move_s", "t_settled_s"):
        np.testing.assert_array_equal(back.extra[key], recorded.extra[key])
        assert back.extra[key].dtype == np.float64
    got, want = back.move_times(), recorded.move_times()
    assert got is not None and want is not None
    np.testing.assert_array_equal(got[0], want[0])
    # the file's own text again, byte for byte
    assert poses_csv_text(back) == text


def test_old_files_without_the_columns_stay_valid(recorded) -> None:
    lines = poses_csv_text(recorded).splitlines()
    old = "\n".join(",".join(line.split(",")[:-3]) for line in lines) + "\n"
    back = parse_poses_csv(old)
    assert "dwell_end" not in back.extra and "t_move_s" not in back.extra
    assert back.move_times() is None and back.recorded_moves() is None
    assert "dwell_end" not in poses_csv_text(back)


def test_values_columns_in_any_order_and_not_recorded_times() -> None:
    header = "t_settled_s,dwell_end," + HEADER + ",t_move_s"
    text = (
        f"{header}\n"
        "1.5,fixed,A,evaluation,0,0,0,0,0,0,2,4,0.25\n"
        " , lost_tracking ,B,evaluation,5,0,0,0,0,0,6,8,\n"  # times not recorded
    )
    p = parse_poses_csv(text)
    assert p.extra["dwell_end"] == ("fixed", "lost_tracking")
    assert p.extra["t_move_s"][0] == 0.25 and p.extra["t_settled_s"][0] == 1.5
    assert np.isnan(p.extra["t_move_s"][1]) and np.isnan(p.extra["t_settled_s"][1])
    assert p.move_times() is None  # not all recorded: the estimator does without them
    rows = poses_csv_text(p).splitlines()
    assert rows[2].endswith(",lost_tracking,,")
    back = parse_poses_csv("\n".join(rows) + "\n")
    np.testing.assert_array_equal(back.extra["t_move_s"], p.extra["t_move_s"])


def test_the_extreme_legal_orderings_are_accepted() -> None:
    # the move sent the instant the previous dwell ends, and the dwell starting as it settles
    p = parse_poses_csv(_two(move="4", settled="6"))
    assert p.extra["t_move_s"].tolist() == [0.25, 4.0]
    p = parse_poses_csv(_two(move="5", settled="5"))  # a zero-length move (already there)
    assert p.extra["t_settled_s"].tolist() == [1.5, 5.0]


@pytest.mark.parametrize(
    ("text", "row", "message"),
    [
        # the columns come as all three
        (f"{HEADER},t_move_s,t_settled_s\nA,evaluation,0,0,0,0,0,0,2,4,0,1\n", 1,
         "missing column 'dwell_end' (dwell_end, t_move_s and t_settled_s come as all three)"),
        (f"{HEADER},dwell_end\nA,evaluation,0,0,0,0,0,0,2,4,fixed\n", 1,
         "missing column 't_move_s' (dwell_end, t_move_s and t_settled_s come as all three)"),
        (f"{HEADER}{MOVES},t_move_s\n", 1, "duplicated column 't_move_s'"),
        (f"{HEADER}{MOVES},t_moved_s\n", 1, "unknown column 't_moved_s'"),
        # non-numeric
        (_two(move="soon"), 3, "column 't_move_s': 'soon' is not a number"),
        (_two(settled="0x10"), 3, "column 't_settled_s': '0x10' is not a number"),
        (_two(move="4.5 s"), 3, "column 't_move_s': '4.5 s' is not a number"),
        # NaN and infinity
        (_two(move="nan"), 3, "t_move_s is nan; move times must be finite"),
        (_two(settled="NaN"), 3, "t_settled_s is nan; move times must be finite"),
        (_two(settled="inf"), 3, "t_settled_s is inf; move times must be finite"),
        (_two(move="-Infinity"), 3, "t_move_s is -inf; move times must be finite"),
        (_two(move="1e400"), 3, "t_move_s is inf; move times must be finite"),
        # one of the two missing
        (_two(move=""), 3, "empty t_move_s: give both move times (t_move_s, t_settled_s) or "
         "neither"),
        (_two(settled=" "), 3, "empty t_settled_s: give both move times"),
        # negative
        (f"{HEADER}{MOVES}\nA,evaluation,0,0,0,0,0,0,2,4,fixed,-0.5,1\n", 2,
         "t_move_s -0.5 is negative; move times are seconds on the acquisition clock"),
        (f"{HEADER}{MOVES}\nA,evaluation,0,0,0,0,0,0,-1,4,fixed,-3,-2\n", 2,
         "t_move_s -3.0 is negative"),
        # out of order within the pose
        (_two(move="5.5", settled="4.5"), 3,
         "t_settled_s 4.5 is before t_move_s 5.5: a move settles after it is sent"),
        (_two(settled="6.25"), 3,
         "t_settled_s 6.25 is after t_start_s 6.0: the dwell starts once the move has settled"),
        (_two(move="7", settled="9"), 3, "t_settled_s 9.0 is after t_start_s 6.0"),
        (f"{HEADER}{MOVES}\nA,evaluation,0,0,0,0,0,0,2,4,fixed,1,2.0000001\n", 2,
         "t_settled_s 2.0000001 is after t_start_s 2.0"),
        # out of order against the previous pose's dwell
        (_two(move="3.999"), 3, "t_move_s 3.999 is before the previous pose's t_end_s 4.0: a "
         "move is sent after the previous dwell ends"),
        (_two(move="0.25", settled="1.5"), 3, "t_move_s 0.25 is before the previous pose's"),
        # dwell_end
        (_two(end="adaptive"), 3, "dwell_end 'adaptive' is unknown; expected one of target, "
         "max_dwell, lost_tracking, fixed"),
        (_two(end="TARGET"), 3, "dwell_end 'TARGET' is unknown"),
        (_two(end=""), 3, "empty dwell_end; expected one of target, max_dwell"),
        (_two(end="=cmd|' /C calc'!A0"), 3, "dwell_end \"=cmd|' /C calc'!A0\" is unknown"),
        (_two(end="x" * 5000), 3, "dwell_end 'xxxxxxxxx"),
        # a row short of the three cells
        (f"{HEADER}{MOVES}\n{P1}\nB,evaluation,5,0,0,0,0,0,6,8,fixed\n", 3,
         "truncated last line has 11 fields, expected 13"),
    ],
)  # fmt: skip
def test_hostile_move_times_are_refused_with_file_and_row(text: str, row: int, message: str):
    with pytest.raises(CsvFormatError) as ei:
        parse_poses_csv(text, name="poses.csv")
    msg = str(ei.value)
    assert msg.startswith(f"poses.csv:{row}: "), msg
    assert message in msg, msg
    assert "\n" not in msg and "np." not in msg and len(msg) < 300


def test_writer_leaves_out_an_incomplete_record(recorded) -> None:
    import dataclasses

    partial = dict(recorded.extra)
    del partial["dwell_end"]
    text = poses_csv_text(dataclasses.replace(recorded, extra=partial))
    assert "t_move_s" not in text.splitlines()[0]
    short = {**recorded.extra, "t_move_s": recorded.extra["t_move_s"][:-1]}
    assert "t_move_s" not in poses_csv_text(dataclasses.replace(recorded, extra=short))
