"""``GET /api/v1/health``: liveness and database reachability, without auth."""

from __future__ import annotations

from typing import Any

import anyio
import anyio.to_thread
from fastapi import APIRouter, Request

from app import __version__

router = APIRouter(tags=["health"])


@router.get("/health", summary="Service and database status (no auth)")
async def health(request: Request) -> dict[str, Any]:
    # Its own small thread limit: a burst of imports or reads cannot queue health behind it.
    limiter = getattr(request.app.state, "health_limiter", None)
    db_ok = await anyio.to_thread.run_sync(request.app.state.db.reachable, limiter=limiter)
    return {
        "status": "ok" if db_ok else "degraded",
        "version": __version__,
        "database": "ok" if db_ok else "unreachable",
        "demo": bool(request.app.state.settings.demo),
        # the demo backfill: "seeding", "ready" or "failed" (None outside demo mode)
        "demo_data": getattr(request.app.state, "demo_status", None),
    }
