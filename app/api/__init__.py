"""The FastAPI application: ``create_app(settings)``.

All resources live under ``/api/v1`` (OpenAPI schema at ``/api/v1/openapi.json``,
interactive docs at ``/api/v1/docs``); the static dashboard is served at ``/``.

Start-up (the lifespan): bring the database schema to head with the migrations, mark
sessions left running by a dead process ``interrupted``, start the session worker, and in
demo mode seed demo devices and history in a background thread, so the server answers
at once.
"""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.middleware.gzip import GZipMiddleware

from app import __version__
from app.api import docs
from app.api.deps import COOKIE_NAME
from app.api.errors import BodySizeLimitMiddleware, install_error_handlers
from app.api.frontend import mount_frontend
from app.api.openapi import install_openapi
from app.api.routes import (
    agent,
    audit,
    auth,
    catalogue,
    devices,
    health,
    imports,
    overview,
    phantoms,
    push,
    reviews,
    schedules,
    sessions,
    trends,
    users,
)
from app.api.security import RequestGuard, SecurityHeaders
from app.hardware.trackers.push import PushHub
from app.jobs.demo import seed_demo
from app.jobs.worker import SessionWorker
from app.settings import Settings
from app.storage.engine import Database
from app.storage.migrations import init_db
from app.storage.repository import ensure_builtins

log = logging.getLogger("trackqa.api")
API_PREFIX = "/api/v1"
_ROUTERS = (
    health,
    auth,
    devices,
    phantoms,
    catalogue,
    sessions,
    reviews,
    imports,
    push,
    trends,
    overview,
    schedules,
    users,
    audit,
    agent,
)


def _start_worker(app: FastAPI, settings: Settings) -> Any:
    """The session worker; it first marks sessions a dead process left ``interrupted``."""
    worker = SessionWorker(
        app.state.db,
        sim_speed=settings.effective_sim_speed(),
        lease_ttl_s=settings.lease_ttl_s,
        heartbeat_s=settings.heartbeat_s,
        phantom_hosts=settings.phantom_hosts,
        tracker_hosts=settings.tracker_hosts,
        ndi_rom_dir=settings.ndi_rom_dir,
    )
    recovered = worker.start()
    if recovered:
        log.warning("marked session(s) %s interrupted after an unclean stop", recovered)
    return worker


def _seed_demo_in_background(app: FastAPI) -> threading.Thread:
    def run() -> None:
        app.state.demo_status = "seeding"
        try:
            seed_demo(app.state.db)
        except Exception:
            app.state.demo_status = "failed"
            log.exception("demo seeding failed")
        else:
            app.state.demo_status = "ready"
            log.info("demo data ready")

    thread = threading.Thread(target=run, name="trackqa-demo-seed", daemon=True)
    thread.start()
    return thread


_frozen = False


def _freeze_startup_objects() -> None:
    """Move what start-up allocated (modules, models, schemas) out of the garbage
    collector's view, once per process (``gc.freeze``).

    A request that builds thousands of objects (a ten-year trend) triggers full
    collections, and each one walked every object the imports had made: a fifth of such
    a request's CPU time. Those objects live as long as the process anyway.
    """
    global _frozen
    if not _frozen:
        gc.collect()
        gc.freeze()
        _frozen = True


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        init_db(settings.database_url)
        app.state.db = Database(
            settings.database_url,
            pool_size=settings.db_pool_size,
            max_overflow=settings.db_max_overflow,
            pool_timeout_s=settings.db_pool_timeout_s,
        )
        app.state.analysis_limiter = anyio.CapacityLimiter(settings.analysis_concurrency)
        # /health has threads of its own: it answers while every other thread is busy.
        app.state.health_limiter = anyio.CapacityLimiter(2)
        with app.state.db.transaction() as s:
            ensure_builtins(s)
        app.state.worker = _start_worker(app, settings) if settings.start_worker else None
        if app.state.worker is not None:  # push: sessions record what the endpoint queues
            app.state.push_hub = app.state.worker.push_hub
        seed = settings.demo and settings.demo_seed
        app.state.demo_thread = _seed_demo_in_background(app) if seed else None
        if settings.demo and not seed:
            app.state.demo_status = "ready"
        _freeze_startup_objects()
        try:
            yield
        finally:
            worker = app.state.worker
            if worker is not None:
                worker.shutdown()
            app.state.db.dispose()

    app = FastAPI(
        title="trackqa",
        version=__version__,
        description="Quality assurance for 6DOF patient tracking systems in radiotherapy.",
        openapi_url=f"{API_PREFIX}/openapi.json",
        docs_url=None,  # served offline by app.api.docs
        redoc_url=None,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.worker = None
    app.state.demo_status = "seeding" if settings.demo else None
    app.state.push_hub = PushHub()
    install_error_handlers(app)
    app.add_middleware(
        BodySizeLimitMiddleware,
        max_upload_bytes=settings.max_upload_bytes,
        max_json_bytes=settings.max_json_bytes,
    )
    # Added after the size limit, so it runs first: no body is read before the token.
    trusted = [*settings.cors_origins, *([settings.base_url] if settings.base_url else [])]
    app.add_middleware(RequestGuard, cookie_name=COOKIE_NAME, trusted_origins=tuple(trusted))
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_credentials=True,
            allow_methods=["*"],
            allow_headers=["*"],
        )
    # Pages, scripts and JSON answers travel gzipped (event streams and answers that are
    # compressed already, like plotly.js, pass through); level 6 costs little CPU.
    app.add_middleware(GZipMiddleware, minimum_size=1000, compresslevel=6)
    app.add_middleware(SecurityHeaders)
    for module in _ROUTERS:
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(docs.router)
    mount_frontend(app)
    install_openapi(app)
    return app
