"""``GET /api/v1/health``: liveness and database reachability, without auth."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from sqlalchemy import text

from app import __version__

router = APIRouter(tags=["health"])


@router.get("/health", summary="Service and database status (no auth)")
def health(request: Request) -> dict[str, Any]:
    db_ok = True
    try:
        with request.app.state.db.session() as db:
            db.execute(text("SELECT 1"))
    except Exception:  # reported, not raised: health must answer even when the DB is down
        db_ok = False
    return {
        "status": "ok" if db_ok else "degraded",
        "version": __version__,
        "database": "ok" if db_ok else "unreachable",
        "demo": bool(request.app.state.settings.demo),
        # the demo backfill: "seeding", "ready" or "failed" (None outside demo mode)
        "demo_data": getattr(request.app.state, "demo_status", None),
    }
