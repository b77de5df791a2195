"""``GET /api/v1/overview``: every device's card on the overview page, in one answer.

The page used to ask, per device, for its newest completed session and three 30-day
trends: 1 + 4 × devices requests. This answers with the same data in three queries.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse
from sqlalchemy import select

from app.api.deps import DbSession, Viewer
from app.api.routes.sessions import session_out
from app.api.schemas import MAX_LIMIT, DeviceOut
from app.storage import repository as repo
from app.storage.models import Device, utcnow

router = APIRouter(tags=["overview"])

#: The sparkline: the worst translational RMSE of each session.
SPARK_METRICS = ("max_rmse.lr_mm", "max_rmse.si_mm", "max_rmse.ap_mm")


@router.get("/overview", summary="Every device with its newest completed session and sparkline")
def overview(
    db: DbSession,
    _: Viewer,
    days: int = Query(default=30, ge=1, le=3660, description="sparkline window in days"),
    active: bool | None = None,
) -> Any:
    """``items``: one entry per device (ordered by name), with ``device`` (as in
    ``GET /devices``), ``last_completed`` (its newest completed session, as in
    ``GET /sessions``, or null) and ``spark``: ``{session_id, at, value}`` points, oldest
    first, of the worst of ``max_rmse.lr_mm/si_mm/ap_mm`` over the last ``days``."""
    since = utcnow() - dt.timedelta(days=days)
    q = select(Device).order_by(Device.name, Device.id).limit(MAX_LIMIT)
    if active is not None:
        q = q.where(Device.active == active)
    devices = list(db.scalars(q))
    ids = [d.id for d in devices]
    latest = repo.latest_sessions(db, ids)
    latest_out = dict(zip(latest, session_out(db, list(latest.values())), strict=True))
    spark = repo.worst_of_trends(db, ids, SPARK_METRICS, since)
    # Plain JSON types already: no second encoding pass.
    return JSONResponse(
        {
            "since": since.isoformat(),
            "metrics": list(SPARK_METRICS),
            "items": [
                {
                    "device": DeviceOut.model_validate(d).model_dump(mode="json"),
                    "last_completed": (
                        latest_out[d.id].model_dump(mode="json") if d.id in latest_out else None
                    ),
                    "spark": spark[d.id],
                }
                for d in devices
            ],
        }
    )
