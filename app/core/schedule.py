"""QA schedules and their due dates, as pure date arithmetic (no I/O).

A schedule says how often a device's QA is done: ``daily``, ``weekly``, ``monthly`` or
every N days (``interval``), with a due window of ``window_days``. Dates are the clinic's
local calendar dates (the caller converts instants with the clinic's time zone):

* the next due date is the last QA's local date plus one day, seven days, one calendar
  month (clamped to the month's end: 31 January → 28 or 29 February) or N days; a
  schedule never done is due on its start date;
* before the due date the schedule is ``upcoming``; from the due date to ``window_days``
  days after it, ``due``; after that, ``overdue``.

So a daily schedule with window 0 done yesterday is ``due`` today and ``overdue``
tomorrow, as QATrack+'s due and overdue states are.
"""

from __future__ import annotations

import calendar
import datetime as dt
from dataclasses import dataclass
from zoneinfo import ZoneInfo

from app.core.vocab import DueStatus, ScheduleKind

SCHEDULE_KINDS: tuple[ScheduleKind, ...] = tuple(ScheduleKind)
DUE_STATUSES: tuple[DueStatus, ...] = tuple(DueStatus)
#: ``every_n_days`` of an ``interval`` schedule: at least daily, at most once a year.
MIN_EVERY_N_DAYS = 1
MAX_EVERY_N_DAYS = 366
#: The due window, in days after the due date.
MAX_WINDOW_DAYS = 366


class ScheduleError(ValueError):
    """A schedule definition that cannot be used."""


@dataclass(frozen=True)
class ScheduleRule:
    kind: str
    every_n_days: int | None = None
    window_days: int = 0

    def __post_init__(self) -> None:
        validate_rule(self.kind, self.every_n_days, self.window_days)


@dataclass(frozen=True)
class DueState:
    """Where a schedule stands on ``today`` (local dates)."""

    today: dt.date
    last_done: dt.date | None
    due_date: dt.date
    #: the last day of the due window; overdue after it
    window_end: dt.date
    status: DueStatus
    #: days past ``window_end`` (0 unless overdue)
    days_overdue: int


def validate_rule(kind: object, every_n_days: object, window_days: object) -> None:
    if kind not in SCHEDULE_KINDS:
        raise ScheduleError(
            f"unknown schedule kind {kind!r}; expected one of {', '.join(SCHEDULE_KINDS)}"
        )
    if kind == ScheduleKind.INTERVAL:
        if type(every_n_days) is not int:
            raise ScheduleError("an 'interval' schedule needs every_n_days (a whole number)")
        if not MIN_EVERY_N_DAYS <= every_n_days <= MAX_EVERY_N_DAYS:
            raise ScheduleError(
                f"every_n_days must be between {MIN_EVERY_N_DAYS} and {MAX_EVERY_N_DAYS}, "
                f"not {every_n_days}"
            )
    elif every_n_days is not None:
        raise ScheduleError(f"every_n_days is only for 'interval' schedules, not {kind!r}")
    if type(window_days) is not int or not 0 <= window_days <= MAX_WINDOW_DAYS:
        raise ScheduleError(f"window_days must be between 0 and {MAX_WINDOW_DAYS}")


def add_months(d: dt.date, months: int) -> dt.date:
    """``d`` plus calendar months, the day clamped to the target month's last day."""
    m0 = d.year * 12 + (d.month - 1) + months
    year, month = divmod(m0, 12)
    last = calendar.monthrange(year, month + 1)[1]
    return dt.date(year, month + 1, min(d.day, last))


def next_due(rule: ScheduleRule, last_done: dt.date) -> dt.date:
    """The due date after QA done on ``last_done``."""
    if rule.kind == ScheduleKind.DAILY:
        return last_done + dt.timedelta(days=1)
    if rule.kind == ScheduleKind.WEEKLY:
        return last_done + dt.timedelta(days=7)
    if rule.kind == ScheduleKind.MONTHLY:
        return add_months(last_done, 1)
    assert rule.every_n_days is not None
    return last_done + dt.timedelta(days=rule.every_n_days)


def local_date(at: dt.datetime, tz: ZoneInfo | dt.tzinfo) -> dt.date:
    """The clinic's calendar date of an instant (naive means UTC)."""
    if at.tzinfo is None:
        at = at.replace(tzinfo=dt.UTC)
    return at.astimezone(tz).date()


def due_state(rule: ScheduleRule, last_done: dt.date | None, start: dt.date,
              today: dt.date) -> DueState:  # fmt: skip
    """The schedule's state on ``today``; ``start`` is its due date while never done."""
    due = start if last_done is None else next_due(rule, last_done)
    window_end = due + dt.timedelta(days=rule.window_days)
    if today < due:
        status = DueStatus.UPCOMING
    elif today <= window_end:
        status = DueStatus.DUE
    else:
        status = DueStatus.OVERDUE
    overdue = max(0, (today - window_end).days)
    return DueState(today, last_done, due, window_end, status, overdue)


def due_state_at(rule: ScheduleRule, last_done_at: dt.datetime | None, start_at: dt.datetime,
                 now: dt.datetime, tz: ZoneInfo | dt.tzinfo) -> DueState:  # fmt: skip
    """:func:`due_state` from instants, in the clinic's time zone ``tz``."""
    last = None if last_done_at is None else local_date(last_done_at, tz)
    return due_state(rule, last, local_date(start_at, tz), local_date(now, tz))
