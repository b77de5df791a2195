"""Due dates over fixed calendar dates: month ends, leap years, windows, time zones."""

from __future__ import annotations

import datetime as dt
from zoneinfo import ZoneInfo

import pytest

from app.core.duration import expected_duration
from app.core.protocols import Protocol, ProtocolPose, get_protocol
from app.core.schedule import (
    ScheduleError,
    ScheduleRule,
    add_months,
    due_state,
    due_state_at,
    next_due,
)

D = dt.date


@pytest.mark.parametrize(
    ("start", "months", "expected"),
    [
        (D(2026, 1, 31), 1, D(2026, 2, 28)),  # clamped to February's end
        (D(2028, 1, 31), 1, D(2028, 2, 29)),  # leap year
        (D(2100, 1, 31), 1, D(2100, 2, 28)),  # 2100 is not a leap year
        (D(2026, 3, 31), 1, D(2026, 4, 30)),
        (D(2026, 12, 15), 1, D(2027, 1, 15)),  # year boundary
        (D(2026, 2, 28), 1, D(2026, 3, 28)),  # no drift back to the 31st
        (D(2024, 2, 29), 12, D(2025, 2, 28)),
    ],
)
def test_add_months(start: dt.date, months: int, expected: dt.date) -> None:
    assert add_months(start, months) == expected


@pytest.mark.parametrize(
    ("rule", "last", "due"),
    [
        (ScheduleRule("daily"), D(2026, 12, 31), D(2027, 1, 1)),
        (ScheduleRule("weekly"), D(2026, 12, 28), D(2027, 1, 4)),
        (ScheduleRule("monthly"), D(2027, 1, 31), D(2027, 2, 28)),
        (ScheduleRule("monthly"), D(2028, 1, 30), D(2028, 2, 29)),
        (ScheduleRule("interval", every_n_days=3), D(2028, 2, 27), D(2028, 3, 1)),
        (ScheduleRule("interval", every_n_days=3), D(2027, 2, 27), D(2027, 3, 2)),
    ],
)
def test_next_due(rule: ScheduleRule, last: dt.date, due: dt.date) -> None:
    assert next_due(rule, last) == due


def test_states_through_the_window() -> None:
    rule = ScheduleRule("weekly", window_days=2)
    last = D(2026, 12, 1)  # due 8 December, window to 10 December
    got = {d: due_state(rule, last, D(2026, 1, 1), D(2026, 12, d)) for d in range(7, 13)}
    assert {d: st.status for d, st in got.items()} == {
        7: "upcoming", 8: "due", 9: "due", 10: "due", 11: "overdue", 12: "overdue",
    }  # fmt: skip
    assert got[12].days_overdue == 2 and got[10].days_overdue == 0
    assert got[7].due_date == D(2026, 12, 8) and got[7].window_end == D(2026, 12, 10)


def test_daily_done_yesterday_is_due_today_and_overdue_tomorrow() -> None:
    rule = ScheduleRule("daily")
    assert due_state(rule, D(2026, 5, 4), D(2026, 1, 1), D(2026, 5, 4)).status == "upcoming"
    assert due_state(rule, D(2026, 5, 4), D(2026, 1, 1), D(2026, 5, 5)).status == "due"
    assert due_state(rule, D(2026, 5, 4), D(2026, 1, 1), D(2026, 5, 6)).status == "overdue"


def test_never_done_is_due_from_its_start() -> None:
    rule = ScheduleRule("monthly", window_days=5)
    st = due_state(rule, None, D(2026, 3, 1), D(2026, 3, 7))
    assert (st.status, st.due_date, st.days_overdue) == ("overdue", D(2026, 3, 1), 1)
    assert due_state(rule, None, D(2026, 3, 1), D(2026, 2, 27)).status == "upcoming"


def test_the_clinic_time_zone_decides_the_day() -> None:
    """QA at 23:30 in Berlin on 1 July is 21:30 UTC: both say 1 July. QA at 00:30 in
    Berlin on 2 July is 22:30 UTC on 1 July: in Berlin it counts for 2 July."""
    rule = ScheduleRule("daily")
    berlin, utc = ZoneInfo("Europe/Berlin"), ZoneInfo("UTC")
    start = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    done = dt.datetime(2026, 7, 1, 22, 30, tzinfo=dt.UTC)  # 00:30 on 2 July in Berlin
    now = dt.datetime(2026, 7, 2, 12, 0, tzinfo=dt.UTC)
    assert due_state_at(rule, done, start, now, berlin).status == "upcoming"  # done today
    assert due_state_at(rule, done, start, now, utc).status == "due"  # done yesterday
    # Across the autumn change (25 Oct 2026, 03:00 CEST -> 02:00 CET) days stay days.
    done = dt.datetime(2026, 10, 24, 22, 30, tzinfo=dt.UTC)  # 00:30 CEST on 25 October
    now = dt.datetime(2026, 10, 25, 23, 30, tzinfo=dt.UTC)  # 00:30 CET on 26 October
    st = due_state_at(rule, done, start, now, berlin)
    assert (st.last_done, st.today, st.status) == (D(2026, 10, 25), D(2026, 10, 26), "due")


@pytest.mark.parametrize(
    ("kind", "every", "window", "message"),
    [
        ("hourly", None, 0, "unknown schedule kind 'hourly'"),
        ("interval", None, 0, "needs every_n_days"),
        ("interval", 0, 0, "between 1 and 366"),
        ("interval", 367, 0, "between 1 and 366"),
        ("interval", 2.5, 0, "needs every_n_days"),
        ("interval", True, 0, "needs every_n_days"),
        ("daily", 3, 0, "only for 'interval'"),
        ("weekly", None, -1, "window_days"),
        ("weekly", None, 10_000, "window_days"),
    ],
)
def test_bad_rules_are_refused(kind: str, every: object, window: object, message: str) -> None:
    with pytest.raises(ScheduleError, match=message):
        ScheduleRule(kind, every, window)  # type: ignore[arg-type]


def test_expected_duration_adds_dwell_settle_and_moves() -> None:
    # One pose 8 mm straight up: every strut lengthens by about the same amount.
    p = Protocol("one", (ProtocolPose("a", "evaluation", ap_mm=0.0, si_mm=0.0, lr_mm=0.0),
                         ProtocolPose("b", "evaluation", lr_mm=8.0)),
                 dwell_s=10.0, settle_margin_s=1.0)  # fmt: skip
    est = expected_duration(p, strut_speed_mm_s=8.0, accel_time_s=0.5)
    assert est.dwell_s == 20.0 and est.settle_s == 2.0
    # home -> a: no travel (0.5 s); a -> b: at most 8 mm of strut travel (<= 1 s + 0.5 s)
    assert 0.5 + 0.5 < est.move_s <= 0.5 + 1.0 + 0.5 + 1e-9
    assert est.total_s == pytest.approx(est.dwell_s + est.settle_s + est.move_s)
    # paper-2016: 112 poses, 15 s dwell and 1 s margin each: 29.9 min before any move.
    paper = expected_duration(get_protocol("paper-2016"))
    assert paper.n_poses == 112 and paper.dwell_s + paper.settle_s == 112 * 16
    assert 30 * 60 < paper.total_s < 40 * 60
