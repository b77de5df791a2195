"""QA schedules, what is due, and how long a protocol takes.

* ``/devices/{id}/schedules`` and ``/schedules/{id}``: each device's schedules (daily,
  weekly, monthly, every N days, with a due window). Physicists and admins change them;
  every change is audited.
* ``GET /due``: every schedule's state today (``upcoming``, ``due``, ``overdue``), for
  the overview and for hospital systems. Dates are the clinic's calendar dates in
  ``TRACKQA_TIMEZONE`` (``Settings.timezone``, default UTC).
* ``GET /protocols/{name}/duration``: the expected real-time duration of a protocol on a
  phantom (dwell + settle margins + moves), shown before a run starts.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, ClassVar

from fastapi import APIRouter, Query, Request, Response
from pydantic import BaseModel, Field, StrictBool, StrictInt

from app.api.deps import DbSession, Physicist, Viewer
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.schemas import Id, Name, Out, Patch, ShortText, Strict, Version
from app.core.duration import ACCEL_TIME_S, STRUT_SPEED_MM_S, expected_duration
from app.core.kinematics import PhantomGeometry
from app.core.schedule import MAX_EVERY_N_DAYS, MAX_WINDOW_DAYS
from app.core.vocab import DUE_WORST_FIRST, DueStatus, ScheduleKind
from app.storage import repository as repo
from app.storage import schedules as store
from app.storage.models import Device, Phantom, Schedule, utcnow

router = APIRouter(tags=["schedules"])

EveryN = Annotated[StrictInt, Field(ge=1, le=MAX_EVERY_N_DAYS, description="interval only")]
Window = Annotated[
    StrictInt, Field(ge=0, le=MAX_WINDOW_DAYS, description="days after the due date before overdue")
]


class ScheduleIn(Strict):
    name: ShortText = ""
    kind: ScheduleKind
    every_n_days: EveryN | None = None
    window_days: Window = 0
    protocol_name: Name | None = Field(
        default=None, description="only this protocol's sessions count; null: any"
    )
    active: StrictBool = True


class SchedulePatch(Patch):
    nullable_fields: ClassVar[frozenset[str]] = frozenset({"every_n_days", "protocol_name"})
    name: ShortText | None = None
    kind: ScheduleKind | None = None
    every_n_days: EveryN | None = None
    window_days: Window | None = None
    protocol_name: Name | None = None
    active: StrictBool | None = None


class ScheduleOut(Out):
    id: int
    device_id: int
    name: str
    kind: str
    every_n_days: int | None
    window_days: int
    protocol_name: str | None
    active: bool
    created_at: dt.datetime
    updated_at: dt.datetime | None


class DueItemOut(BaseModel):
    device_id: int
    device_name: str
    schedule_id: int | None = Field(description="null: the device has no schedule of its own "
                                    "and is due every qa_frequency_days days (1)")  # fmt: skip
    implicit: bool
    name: str
    kind: ScheduleKind
    every_n_days: int | None
    window_days: int
    protocol_name: str | None
    status: DueStatus
    due_date: dt.date = Field(description="local calendar date")
    window_end: dt.date = Field(description="last local date of the due window")
    days_overdue: int
    last_done_at: dt.datetime | None = Field(description="the newest completed session counted")
    last_session_id: int | None


class DueSummary(BaseModel):
    overdue: int
    due: int
    upcoming: int


class DueOut(BaseModel):
    timezone: str
    today: dt.date
    now: dt.datetime
    summary: DueSummary = Field(description="schedules per status")
    items: list[DueItemOut]


class DurationOut(BaseModel):
    protocol: str
    version: int
    phantom_id: int | None
    n_poses: int
    dwell_s: float
    settle_s: float
    move_s: float
    expected_duration_s: float
    model: str


def _timezone(request: Request) -> str:
    return str(getattr(request.app.state.settings, "timezone", "UTC"))


def _protocol_known(db: DbSession, name: str | None) -> None:
    if name is None:
        return
    try:
        repo.resolve_protocol(db, name)
    except repo.NotFoundError:
        raise ApiError(422, f"protocol_name: unknown protocol {name!r}",
                       "validation_error") from None  # fmt: skip


@router.get("/devices/{device_id}/schedules", response_model=list[ScheduleOut],
            summary="A device's QA schedules")  # fmt: skip
def list_device_schedules(device_id: Id, db: DbSession, _: Viewer) -> list[Schedule]:
    repo.get(db, Device, device_id)
    return store.list_schedules(db, device_id)


@router.post("/devices/{device_id}/schedules", response_model=ScheduleOut, status_code=201,
             summary="Add a QA schedule to a device")  # fmt: skip
def create_schedule(device_id: Id, body: ScheduleIn, db: DbSession, user: Physicist) -> Schedule:
    repo.get(db, Device, device_id)
    _protocol_known(db, body.protocol_name)
    sch = store.create_schedule(db, device_id, user_id=user.id, **body.model_dump())
    db.commit()
    return sch


@router.get("/schedules/{schedule_id}", response_model=ScheduleOut, summary="One schedule")
def get_schedule(schedule_id: Id, db: DbSession, _: Viewer) -> Schedule:
    return repo.get(db, Schedule, schedule_id)


@router.patch("/schedules/{schedule_id}", response_model=ScheduleOut,
              summary="Change a schedule")  # fmt: skip
def update_schedule(schedule_id: Id, body: SchedulePatch, db: DbSession,
                    user: Physicist) -> Schedule:  # fmt: skip
    repo.get(db, Schedule, schedule_id)
    changes = body.model_dump(exclude_unset=True)
    _protocol_known(db, changes.get("protocol_name"))
    sch = store.update_schedule(db, schedule_id, changes, user_id=user.id)
    db.commit()
    return sch


@router.delete("/schedules/{schedule_id}", status_code=204, summary="Delete a schedule")
def delete_schedule(schedule_id: Id, db: DbSession, user: Physicist) -> Response:
    repo.get(db, Schedule, schedule_id)
    store.delete_schedule(db, schedule_id, user_id=user.id)
    db.commit()
    return Response(status_code=204)


def due_answer(db: DbSession, request: Request, device_id: int | None = None) -> dict[str, Any]:
    tz = _timezone(request)
    now = utcnow()
    items = store.due_items(db, tz=tz, now=now,
                            device_ids=None if device_id is None else [device_id])  # fmt: skip
    out = [i.to_dict() for i in items]
    summary = {k: sum(1 for i in items if i.status == k) for k in DUE_WORST_FIRST}
    from zoneinfo import ZoneInfo

    today = now.astimezone(ZoneInfo(tz)).date()
    return {"timezone": tz, "today": today, "now": now, "summary": summary, "items": out}


@router.get("/due", response_model=DueOut, summary="What QA is due, per device and schedule",
            responses=errors(s404="The device named by device_id does not exist"))  # fmt: skip
def due(
    request: Request,
    db: DbSession,
    _: Viewer,
    device_id: Id | None = None,
    status: Annotated[list[DueStatus] | None, Query()] = None,
) -> Any:
    """Every active schedule of every active device with its state today: ``upcoming``
    (before the due date), ``due`` (from the due date to the end of its window) or
    ``overdue``, in the clinic's time zone (``timezone``). Overdue first, then due, then
    upcoming; ``status`` (repeatable) keeps only those states. A device without schedules
    appears with its implicit one (``implicit: true``)."""
    if device_id is not None:
        repo.get(db, Device, device_id)
    answer = due_answer(db, request, device_id)
    order = {s: n for n, s in enumerate(DUE_WORST_FIRST)}
    items = sorted(answer["items"], key=lambda i: (order[i["status"]], i["due_date"]))
    if status:
        items = [i for i in items if i["status"] in status]
    answer["items"] = items
    return answer


@router.get("/protocols/{name}/duration", response_model=DurationOut,
            tags=["protocols and profiles"],
            summary="Expected duration of a protocol on a phantom")  # fmt: skip
def protocol_duration(
    name: Name,
    db: DbSession,
    _: Viewer,
    version: Version | None = None,
    phantom_id: Id | None = None,
) -> Any:
    """Dwell times, settle margins and moves summed, in real-time seconds. A move takes the
    longest strut travel (inverse kinematics of the phantom's geometry, the default one
    without ``phantom_id``) at the reference hexapod's strut speed, plus an acceleration
    allowance; the first move starts from home."""
    try:
        protocol = repo.resolve_protocol(db, name, version)
    except repo.NotFoundError as exc:
        raise ApiError(404, str(exc), "not_found") from None
    geometry = None
    if phantom_id is not None:
        ph = repo.find(db, Phantom, phantom_id)
        if ph is None:
            raise ApiError(422, f"phantom {phantom_id} does not exist", "validation_error")
        if ph.geometry:
            try:
                geometry = PhantomGeometry.from_dict(ph.geometry)
            except (TypeError, ValueError) as exc:
                raise ApiError(422, f"phantom {phantom_id} geometry: {exc}",
                               "validation_error") from None  # fmt: skip
    est = expected_duration(protocol, geometry)
    return {
        "protocol": protocol.name,
        "version": protocol.version,
        "phantom_id": phantom_id,
        **est.to_dict(),
        "model": f"dwell + settle margin + moves at {STRUT_SPEED_MM_S:g} mm/s strut speed "
        f"+ {ACCEL_TIME_S:g} s per move",
    }
