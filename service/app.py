"""The FastAPI application: ``create_app(settings)``; ``app_factory`` for uvicorn --factory."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware

from autoragdoll.service.api import errors
from autoragdoll.service.api.limits import BodyLimitMiddleware
from autoragdoll.service.api.routes import artifacts, health, jobs
from autoragdoll.service.jobstore import open_store
from autoragdoll.service.queue import JobQueue
from autoragdoll.service.retention import sweep, sweep_orphans
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import open_storage

log = logging.getLogger(__name__)
API_VERSION = "1.0.0"
EXPOSED_HEADERS = ["Location", "Retry-After", "ETag", "Content-Range", "Content-Disposition"]


async def _sweep_forever(app: FastAPI) -> None:
    """Delete expired jobs, and files no job owns, every ``sweep_interval_s`` seconds."""
    settings: Settings = app.state.settings
    while True:
        try:
            await run_in_threadpool(sweep, app.state.store, app.state.storage)
            await run_in_threadpool(sweep_orphans, app.state.store, app.state.storage,
                                    grace_s=settings.orphan_grace_s)
        except Exception:  # a failed sweep is retried on the next tick
            log.exception("retention sweep failed")
        await asyncio.sleep(settings.sweep_interval_s)


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    task = asyncio.create_task(_sweep_forever(app))
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API wired to the store, storage and queue that ``settings`` select."""
    cfg = settings or Settings()
    app = FastAPI(
        title="autoragdoll", version=API_VERSION, lifespan=_lifespan,
        description="Upload a mesh; get back an animation skeleton, a rigged glTF, a physics "
                    "ragdoll (JSON and MJCF) and stage timings. Jobs run on a queue.",
    )
    app.state.settings = cfg
    app.state.store = open_store(cfg)
    app.state.storage = open_storage(cfg)
    app.state.queue = JobQueue(cfg)
    errors.install(app)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=cfg.max_body_bytes)
    if cfg.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=cfg.cors_origins, allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["*"], expose_headers=EXPOSED_HEADERS,
        )
    app.include_router(jobs.router)
    app.include_router(artifacts.router)
    app.include_router(health.router)
    return app


def app_factory() -> FastAPI:
    """Entry point for ``uvicorn --factory autoragdoll.service.app:app_factory`` (settings from env)."""
    return create_app(Settings())
