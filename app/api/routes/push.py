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
from typing import Any

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from app.api.deps import DbSession, Operator
from app.api.errors import ApiError, not_found
from app.api.schemas import Id
from app.hardware.trackers.push import MAX_BUFFERED_FRAMES, PushHub
from app.storage.audit import audit
from app.storage.models import Device

router = APIRouter(tags=["push"])

__all__ = ["MAX_BUFFERED_FRAMES", "PushHub", "get_hub", "router"]


def get_hub(request: Request) -> PushHub:
    hub = getattr(request.app.state, "push_hub", None)
    if hub is None:
        hub = request.app.state.push_hub = PushHub()
    return hub


@router.post("/devices/{device_id}/frames", status_code=202, summary="Push a batch of frames")
async def push_frames(
    device_id: Id, request: Request, db: DbSession, user: Operator
) -> dict[str, Any]:
    from app.importers import ImportFormatError
    from app.importers.push import parse_push_batch

    received_at_s = time.time()
    device = db.get(Device, device_id)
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
