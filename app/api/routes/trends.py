"""``GET /api/v1/devices/{id}/trends``: one metric of a device's results over time."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse

from app.api.deps import DbSession, Viewer
from app.api.schemas import Id, SafeText, Timestamp
from app.storage import repository as repo

router = APIRouter(tags=["trends"])


@router.get("/devices/{device_id}/trends", summary="A metric over time, with tolerance levels")
def device_trend(
    device_id: Id,
    db: DbSession,
    _: Viewer,
    metric: Annotated[
        SafeText,
        Query(
            max_length=200,
            description=(
                "max_rmse.<axis>, table_i.<group>.<axis>, pose.<pose_id>.rmse.<axis>, "
                "pose.<pose_id>.error.<axis>, calibration.lever_arm_mm, ... "
                "(axes lr_mm si_mm ap_mm pitch_deg roll_deg yaw_deg)"
            ),
        ),
    ] = "max_rmse.si_mm",
    from_: Annotated[Timestamp | None, Query(alias="from")] = None,
    to: Timestamp | None = None,
) -> Any:
    """Points (oldest first) with the session time ``at``, ``value``, ``verdict``,
    ``conditions``, ``session_id`` and the judging profile's ``tolerance`` and ``action``
    levels; the top level repeats the newest point's levels for drawing bands."""
    # Already plain JSON types: skip FastAPI's per-value re-encoding of every point.
    return JSONResponse(repo.trends(db, device_id, metric, since=from_, until=to).to_dict())
