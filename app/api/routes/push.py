"""``POST /api/v1/devices/{id}/frames``: a tracker-side program pushes frames in batches.

Batches (``trackqa.push/1``, validated by :func:`app.importers.push.parse_push_batch`) are
stamped with the server's receive time as ``host_time_s`` and appended, in order, to the
device's push buffer on this server (:class:`~app.hardware.trackers.push.PushHub`,
``app.state.push_hub``, the session worker's hub). A session of a device whose tracker
source is ``push:`` records them (:class:`~app.hardware.trackers.push.PushSource`); a
batch whose times do not follow the previous one is refused, so the stream never goes
backwards.
"""

from __future__ import annotations

import time
from typing import Any, Literal

from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from app.api.deps import DbSession, Operator
from app.api.errors import ApiError, not_found
from app.api.openapi import errors
from app.api.schemas import Id
from app.hardware.trackers.push import MAX_BUFFERED_FRAMES, PushHub
from app.importers.push import MAX_FRAMES
from app.storage import repository as repo
from app.storage.audit import audit
from app.storage.models import Device

router = APIRouter(tags=["push"])


class PushFrame(BaseModel):
    """One frame of a ``trackqa.push/1`` batch (documentation; the parser checks it)."""

    model_config = ConfigDict(extra="forbid")
    t_s: float = Field(description="tracker clock; increasing within and across batches")
    x_mm: float | None = None
    y_mm: float | None = None
    z_mm: float | None = None
    qw: float | None = None
    qx: float | None = None
    qy: float | None = None
    qz: float | None = None
    valid: Literal[0, 1] | bool = 1
    device_frame: float | None = None


class PushBatch(BaseModel):
    model_config = ConfigDict(extra="forbid")
    schema_: Literal["trackqa.push/1"] | None = Field(default=None, alias="schema")
    device: str | None = None
    frames: list[PushFrame] = Field(min_length=1, max_length=MAX_FRAMES)


_BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": PushBatch.model_json_schema(ref_template="#/components/schemas/{model}")
            }
        },
    }
}

__all__ = ["MAX_BUFFERED_FRAMES", "PushHub", "get_hub", "router"]


def get_hub(request: Request) -> PushHub:
    hub = getattr(request.app.state, "push_hub", None)
    if hub is None:
        hub = request.app.state.push_hub = PushHub()
    return hub


@router.post(
    "/devices/{device_id}/frames",
    status_code=202,
    summary="Push a batch of frames",
    openapi_extra=_BATCH_BODY,
    responses=errors(
        400,
        413,
        s422="The batch breaks a rule: frames out of order, not a unit quaternion, ...",
        s429="Too many frames wait for a session to read them",
    ),
)
async def push_frames(
    device_id: Id, request: Request, db: DbSession, user: Operator
) -> dict[str, Any]:
    from app.importers import ImportFormatError
    from app.importers.push import parse_push_batch

    received_at_s = time.time()
    device = repo.find(db, Device, device_id)
    if device is None:
        raise not_found("device", device_id)
    raw = await request.body()
    hub = get_hub(request)
    try:
        frames = parse_push_batch(
            raw,
            received_at_s=received_at_s,
            after_t_s=hub.last_t_s(device_id),
            max_bytes=request.app.state.settings.max_json_bytes,
            name=f"device {device_id} push",
        )
        waiting = hub.append(device_id, frames)
    except ImportFormatError as exc:
        raise ApiError(422, str(exc), "bad_batch") from None
    except OverflowError as exc:
        raise ApiError(429, str(exc), "too_many_frames") from None
    n_invalid = int((~frames.valid).sum())
    # Every batch is audited: who sent which frames into the record, and when. The commit
    # waits for the audit chain's lock, so it runs off the event loop.
    detail = {
        "n_frames": len(frames),
        "n_invalid": n_invalid,
        "first_t_s": float(frames.t_s[0]),
        "last_t_s": float(frames.t_s[-1]),
        "waiting": waiting,
    }
    audit(db, "device.push", "device", device_id, user_id=user.id, detail=detail)
    await run_in_threadpool(db.commit)
    return {
        "accepted": len(frames),
        "invalid": n_invalid,
        "last_t_s": float(frames.t_s[-1]),
        "waiting": waiting,
    }
