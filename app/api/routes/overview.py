"""``GET /api/v1/overview``: every device's card on the overview page, in one answer.

The page used to ask, per device, for its newest completed session and three 30-day
trends: 1 + 4 × devices requests. This answers with the same data in a fixed number
of queries, none per device.
"""

from __future__ import annotations

import datetime as dt
from typing import Any
from zoneinfo import ZoneInfo

from fastapi import APIRouter, Query, Request
from fastapi.responses import JSONResponse

from app.api.deps import DbSession, Viewer
from app.api.routes.sessions import session_out
from app.api.schemas import MAX_LIMIT, DeviceOut
from app.core.schedule import local_date
from app.core.vocab import DUE_WORST_FIRST, DueStatus, VerdictStatus
from app.storage import repository as repo
from app.storage import schedules as sched
from app.storage.models import Device, utcnow
from app.storage.repository import unreviewed_count

router = APIRouter(tags=["overview"])

#: The sparkline: the worst translational RMSE of each session.
SPARK_METRICS = ("max_rmse.lr_mm", "max_rmse.si_mm", "max_rmse.ap_mm")


@router.get("/overview", summary="Every device with its newest completed session and sparkline")
def overview(
    request: Request,
    db: DbSession,
    _: Viewer,
    days: int = Query(default=30, ge=1, le=3660, description="sparkline window in days"),
    active: bool | None = None,
) -> Any:
    """``items``: one entry per device (ordered by name), with ``device`` (as in
    ``GET /devices``), ``last_completed`` (its newest completed session, as in
    ``GET /sessions``, or null) and ``spark``: ``{session_id, at, value}`` points, oldest
    first, of the worst of ``max_rmse.lr_mm/si_mm/ap_mm`` over the last ``days``.

    Each item also has ``due`` (its schedules' states, as in ``GET /due``), ``due_status``
    (the worst of them), ``done_today`` (a completed session on the clinic's ``today``) and
    ``running`` (its newest queued, running or analyzing session, or null). ``summary`` counts the
    active devices shown: ``overdue`` and ``due`` (devices with a schedule in that state),
    ``action`` and ``tolerance`` (by their last completed verdict), ``running``, and
    ``unreviewed`` (sessions of those devices whose current result awaits sign-off)."""
    since = utcnow() - dt.timedelta(days=days)
    devices: list[Device] = repo.list_devices(db, active=active, limit=MAX_LIMIT).items
    ids = [d.id for d in devices]
    latest = repo.latest_sessions(db, ids)
    latest_out = dict(zip(latest, session_out(db, list(latest.values())), strict=True))
    spark = repo.worst_of_trends(db, ids, SPARK_METRICS, since)
    tz = str(getattr(request.app.state.settings, "timezone", "UTC"))
    due: dict[int, list[dict[str, Any]]] = {i: [] for i in ids}
    # A retired device is not due: its due list stays empty and it counts in no summary.
    for item in sched.due_items(db, tz=tz, device_ids=ids):
        due[item.device_id].append(item.to_dict())
    running = repo.running_sessions(db, ids)
    running_out = dict(zip(running, session_out(db, list(running.values())), strict=True))
    # Every device listed (no filter, none cut off by the limit): no device join needed.
    every_device = active is None and len(devices) < MAX_LIMIT
    unreviewed = unreviewed_count(db, None if every_device else ids)

    today = utcnow().astimezone(ZoneInfo(tz)).date()

    def done_today(device_id: int) -> bool:
        last = latest.get(device_id)
        return last is not None and local_date(last.created_at, ZoneInfo(tz)) >= today

    def worst(device_id: int) -> str | None:
        states = {d["status"] for d in due[device_id]}
        return next((k for k in DUE_WORST_FIRST if k in states), None)

    def verdict_of(device_id: int) -> str | None:
        out = latest_out.get(device_id)
        return None if out is None else out.verdict

    in_use = [d.id for d in devices if d.active]
    summary = {
        DueStatus.OVERDUE: sum(1 for i in ids if worst(i) == DueStatus.OVERDUE),
        DueStatus.DUE: sum(1 for i in ids if worst(i) == DueStatus.DUE),
        VerdictStatus.ACTION: sum(1 for i in in_use if verdict_of(i) == VerdictStatus.ACTION),
        VerdictStatus.TOLERANCE: sum(1 for i in in_use if verdict_of(i) == VerdictStatus.TOLERANCE),
        "running": len(running),
        "unreviewed": unreviewed,
    }
    # Plain JSON types already: no second encoding pass.
    return JSONResponse(
        {
            "since": since.isoformat(),
            "metrics": list(SPARK_METRICS),
            "timezone": tz,
            "today": today.isoformat(),
            "summary": summary,
            "items": [
                {
                    "device": DeviceOut.model_validate(d).model_dump(mode="json"),
                    "last_completed": (
                        latest_out[d.id].model_dump(mode="json") if d.id in latest_out else None
                    ),
                    "spark": spark[d.id],
                    "due": due[d.id],
                    "due_status": worst(d.id),
                    "done_today": done_today(d.id),
                    "running": (
                        running_out[d.id].model_dump(mode="json") if d.id in running_out else None
                    ),
                }
                for d in devices
            ],
        }
    )
