"""QA schedules of devices and their due dates, on a ``Session``.

Schedules are configuration: they may be changed or deleted, and each change writes an
audit event (``schedule.create`` / ``schedule.update`` / ``schedule.delete``, with the
values before and after) through the project's one audit writer. Like the repository,
these functions flush and never commit.

A device without schedules keeps the behaviour it had before schedules existed: it is
due every ``qa_frequency_days`` days (1 when unset), an *implicit* schedule with no id.
A completed session counts as the QA done on its local calendar date (``created_at`` in
the clinic's time zone, ``Settings.timezone``); a schedule with a ``protocol_name``
counts only that protocol's sessions.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any
from zoneinfo import ZoneInfo

from sqlalchemy import null, select, union_all
from sqlalchemy.orm import Session

from app.core.schedule import ScheduleError, ScheduleRule, due_state_at, validate_rule
from app.core.text import check_text
from app.core.vocab import ScheduleKind
from app.storage import repository as repo
from app.storage.audit import audit
from app.storage.models import Device, QASession, Schedule, utcnow
from app.storage.vocab import SessionStatus

#: The fields a client may set.
FIELDS = ("name", "kind", "every_n_days", "window_days", "protocol_name", "active")
MAX_NAME_CHARS = 100


def _config(sch: Schedule) -> dict[str, Any]:
    return {f: getattr(sch, f) for f in FIELDS}


def _check(values: dict[str, Any]) -> None:
    try:
        validate_rule(values["kind"], values.get("every_n_days"), values.get("window_days", 0))
    except ScheduleError as exc:
        raise repo.InvalidError(str(exc)) from None
    for key in ("name", "protocol_name"):
        v = values.get(key)
        if v is None:
            continue
        if not isinstance(v, str) or len(v) > MAX_NAME_CHARS:
            raise repo.InvalidError(f"{key} must be text of at most {MAX_NAME_CHARS} characters")
        try:
            check_text(v)
        except ValueError as exc:
            raise repo.InvalidError(f"{key}: {exc}") from None


def list_schedules(s: Session, device_id: int | None = None) -> list[Schedule]:
    q = select(Schedule).order_by(Schedule.device_id, Schedule.id)
    if device_id is not None:
        q = q.where(Schedule.device_id == device_id)
    return list(s.scalars(q))


def create_schedule(s: Session, device_id: int, *, user_id: int | None = None,
                    **values: Any) -> Schedule:  # fmt: skip
    """A new schedule of ``device_id`` (NotFoundError if the device does not exist)."""
    repo.get(s, Device, device_id)
    values = {"name": "", "window_days": 0, "active": True, "every_n_days": None, **values}
    unknown = sorted(set(values) - set(FIELDS))
    if unknown:
        raise repo.InvalidError(f"unknown schedule field {unknown[0]!r}")
    _check(values)
    sch = Schedule(device_id=device_id, **values)
    s.add(sch)
    s.flush()
    audit(s, "schedule.create", "schedule", sch.id, user_id=user_id,
          detail={"device_id": device_id, "after": _config(sch)})  # fmt: skip
    return sch


def update_schedule(s: Session, schedule_id: int, changes: dict[str, Any], *,
                    user_id: int | None = None) -> Schedule:  # fmt: skip
    """Apply ``changes``; the result must still be a valid schedule. Changing the kind away
    from ``interval`` drops ``every_n_days`` unless the changes set it."""
    sch = repo.get(s, Schedule, schedule_id)
    unknown = sorted(set(changes) - set(FIELDS))
    if unknown:
        raise repo.InvalidError(f"unknown schedule field {unknown[0]!r}")
    before = _config(sch)
    after = {**before, **changes}
    if (
        "kind" in changes
        and changes["kind"] != ScheduleKind.INTERVAL
        and "every_n_days" not in changes
    ):
        after["every_n_days"] = None
    _check(after)
    for key, value in after.items():
        setattr(sch, key, value)
    sch.updated_at = utcnow()
    s.flush()
    audit(s, "schedule.update", "schedule", sch.id, user_id=user_id,
          detail={"device_id": sch.device_id, "before": before, "after": after})  # fmt: skip
    return sch


def delete_schedule(s: Session, schedule_id: int, *, user_id: int | None = None) -> None:
    sch = repo.get(s, Schedule, schedule_id)
    before = _config(sch)
    device_id = sch.device_id
    s.delete(sch)
    s.flush()
    audit(s, "schedule.delete", "schedule", schedule_id, user_id=user_id,
          detail={"device_id": device_id, "before": before})  # fmt: skip


# --------------------------------------------------------------------------- due dates


@dataclass
class DueItem:
    """One schedule of one device, where it stands today."""

    device_id: int
    device_name: str
    schedule_id: int | None  # None: the implicit schedule of a device without any
    name: str
    kind: str
    every_n_days: int | None
    window_days: int
    protocol_name: str | None
    status: str
    due_date: dt.date
    window_end: dt.date
    days_overdue: int
    last_done_at: dt.datetime | None
    last_session_id: int | None

    def to_dict(self) -> dict[str, Any]:
        out = dict(self.__dict__)
        out["implicit"] = self.schedule_id is None
        out["due_date"] = self.due_date.isoformat()
        out["window_end"] = self.window_end.isoformat()
        out["last_done_at"] = self.last_done_at.isoformat() if self.last_done_at else None
        return out


def _last_done(
    s: Session, device_ids: Sequence[int]
) -> dict[tuple[int, str | None], tuple[dt.datetime, int]]:
    """Newest completed session per device (protocol key None) and per device and protocol
    of its active schedules: its ``created_at`` and id, in one query.

    Each newest row is the first of a backward walk of ``ix_qa_sessions_device_created``
    (newest ``created_at``, then id): a window over every completed session of every device
    read the whole history (ten years of daily QA) on each call.
    """
    if not device_ids:
        return {}

    def newest(device_id: Any, protocol: Any = None) -> Any:
        q = select(QASession.id).where(
            QASession.device_id == device_id, QASession.status == SessionStatus.COMPLETED
        )
        if protocol is not None:
            q = q.where(QASession.protocol_name == protocol)
        return q.order_by(QASession.created_at.desc(), QASession.id.desc()).limit(1)

    keys = [select(Device.id.label("device_id"), null().label("protocol"),
                   newest(Device.id).correlate(Device).scalar_subquery().label("sid"))
            .where(Device.id.in_(list(device_ids)))]  # fmt: skip
    pairs = (
        select(Schedule.device_id, Schedule.protocol_name)
        .where(Schedule.device_id.in_(list(device_ids)), Schedule.active.is_(True),
               Schedule.protocol_name.is_not(None))
        .distinct()
        .subquery()
    )  # fmt: skip
    keys.append(select(pairs.c.device_id, pairs.c.protocol_name,
                       newest(pairs.c.device_id, pairs.c.protocol_name)
                       .correlate(pairs).scalar_subquery().label("sid")))  # fmt: skip
    found = union_all(*keys).subquery()
    rows = s.execute(
        select(found.c.device_id, found.c.protocol, QASession.created_at, QASession.id)
        .join(QASession, QASession.id == found.c.sid)
    ).all()  # fmt: skip
    out: dict[tuple[int, str | None], tuple[dt.datetime, int]] = {}
    for device_id, protocol, at, sid in rows:
        out[(device_id, protocol)] = (at if at.tzinfo else at.replace(tzinfo=dt.UTC), sid)
    return out


def due_items(s: Session, *, tz: str = "UTC", now: dt.datetime | None = None,
              device_ids: Sequence[int] | None = None,
              include_inactive: bool = False) -> list[DueItem]:  # fmt: skip
    """Every active schedule of every active device (or of ``device_ids``), with its state
    at ``now`` in the time zone ``tz``, devices by name, schedules by id."""
    zone = ZoneInfo(tz)
    now = now or utcnow()
    q = select(Device).order_by(Device.name, Device.id)
    if device_ids is not None:
        q = q.where(Device.id.in_(list(device_ids)))
    if not include_inactive:
        q = q.where(Device.active.is_(True))
    devices = list(s.scalars(q))
    ids = [d.id for d in devices]
    schedules: dict[int, list[Schedule]] = {}
    if ids:
        for sch in s.scalars(
            select(Schedule).where(Schedule.device_id.in_(ids)).order_by(Schedule.id)
        ):
            schedules.setdefault(sch.device_id, []).append(sch)
    last = _last_done(s, ids)
    out: list[DueItem] = []
    for d in devices:
        rows = schedules.get(d.id)
        items: list[tuple[int | None, str, str, int | None, int, str | None, dt.datetime]]
        if rows is None:  # the implicit schedule: every qa_frequency_days days
            n = d.qa_frequency_days or 1
            implicit = ScheduleKind.DAILY if n == 1 else ScheduleKind.INTERVAL
            items = [(None, "", implicit, None if n == 1 else n, 0, None, d.created_at)]
        else:
            items = [(r.id, r.name, r.kind, r.every_n_days, r.window_days, r.protocol_name,
                      r.created_at) for r in rows if r.active]  # fmt: skip
        for sid, name, kind, every, window, protocol, start in items:
            rule = ScheduleRule(kind, every, window)
            done = last.get((d.id, protocol))
            st = due_state_at(rule, done[0] if done else None, start, now, zone)
            out.append(DueItem(
                device_id=d.id, device_name=d.name, schedule_id=sid, name=name, kind=kind,
                every_n_days=every, window_days=window, protocol_name=protocol,
                status=st.status, due_date=st.due_date, window_end=st.window_end,
                days_overdue=st.days_overdue, last_done_at=done[0] if done else None,
                last_session_id=done[1] if done else None,
            ))  # fmt: skip
    return out
