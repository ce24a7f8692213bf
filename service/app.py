"""The FastAPI application: ``create_app(settings)``; ``app_factory`` for uvicorn --factory."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware

from autoragdoll.service import audit
from autoragdoll.service.api import errors
from autoragdoll.service.api.auth import AccessMiddleware, refuse_unprotected_start
from autoragdoll.service.api.limits import BodyLimitMiddleware
from autoragdoll.service.api.routes import artifacts, events, health, jobs, meta, ui
from autoragdoll.service.jobstore import open_store
from autoragdoll.service.queue import JobQueue
from autoragdoll.service.recovery import recover_lapsed_claims
from autoragdoll.service.retention import sweep, sweep_orphans
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import open_storage
from autoragdoll.service.tenants import open_access_store

log = logging.getLogger(__name__)
API_VERSION = "1.0.0"
RECOVERY_TICKS_PER_LEASE = 3
EXPOSED_HEADERS = ["Location", "Retry-After", "ETag", "Content-Range", "Content-Disposition",
                   "Idempotent-Replayed", "WWW-Authenticate"]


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


async def _recover_forever(app: FastAPI) -> None:
    """Requeue jobs whose worker stopped renewing its claim, three times per lease period."""
    settings: Settings = app.state.settings
    failing = False
    while True:
        try:
            await run_in_threadpool(recover_lapsed_claims, app.state.store, app.state.queue,
                                    settings)
            failing = False
        except Exception as exc:  # retried on the next tick (a store outage, a full disk)
            if not failing:
                log.exception("claim recovery failed; retrying every tick")
            else:
                log.debug("claim recovery failed again: %s", exc)
            failing = True
        await asyncio.sleep(settings.lease_s / RECOVERY_TICKS_PER_LEASE)


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    tasks = [asyncio.create_task(_sweep_forever(app)), asyncio.create_task(_recover_forever(app))]
    try:
        yield
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API wired to the store, storage and queue that ``settings`` select.

    Raises SystemExit when ``settings.host`` is not loopback and no API key exists."""
    cfg = settings or Settings()
    app = FastAPI(
        title="autoragdoll", version=API_VERSION, lifespan=_lifespan, docs_url=None, redoc_url=None,
        description="Upload a mesh; get back an animation skeleton, a rigged glTF, a physics "
                    "ragdoll (JSON and MJCF) and stage timings. Jobs run on a queue.",
    )
    app.state.settings = cfg
    app.state.store = open_store(cfg)
    app.state.access = open_access_store(cfg, app.state.store)
    refuse_unprotected_start(cfg, app.state.access)
    app.state.storage = open_storage(cfg)
    app.state.queue = JobQueue(cfg)
    audit.ensure_visible()
    errors.install(app)
    # Outermost last: CORS, then the caller's key and limits, then the body size and deadline.
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=cfg.max_body_bytes,
                       deadline_s=cfg.upload_deadline_s)
    app.add_middleware(AccessMiddleware, settings=cfg, access=app.state.access,
                       store=app.state.store)
    if cfg.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=cfg.cors_origins, allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["*"], expose_headers=EXPOSED_HEADERS,
        )
    app.include_router(events.router)  # before jobs: /v1/jobs/{id}/events
    app.include_router(jobs.router)
    app.include_router(artifacts.router)
    app.include_router(health.router)
    app.include_router(meta.router)
    ui.install(app)
    install_openapi(app)
    return app


# Answers any /v1/ operation can give before (or besides) its own: no or a bad key, the key's
# rate, a body over the size limit or past the upload deadline, and an unexpected error.
COMMON_V1_PROBLEMS = (401, 408, 413, 429, 500, 503)
BEARER_SCHEME = {"type": "http", "scheme": "bearer",
                 "description": "An API key from `autoragdoll keys create` (not needed in open "
                                "mode: loopback bind and no key exists)."}


# A whole valid submission (a tetrahedron), so clients and fuzzers see one that is accepted.
SUBMIT_EXAMPLE = {"file": "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
                  "options": '{"shape": "capsule"}'}


def install_openapi(app: FastAPI) -> None:
    """Extend the generated document with the Bearer scheme and the common answers."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = generate()
        spec.setdefault("components", {}).setdefault("securitySchemes", {})["bearer"] = BEARER_SCHEME
        submit = spec["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]
        submit["multipart/form-data"]["example"] = SUBMIT_EXAMPLE
        for path, operations in spec["paths"].items():
            for op in operations.values():
                codes = COMMON_V1_PROBLEMS if path.startswith("/v1/") else (500,)
                for status, answer in errors.problem_responses(*codes).items():
                    op.setdefault("responses", {}).setdefault(str(status), answer)
                if path.startswith("/v1/"):
                    op["security"] = [{"bearer": []}, {}]
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]


def app_factory() -> FastAPI:
    """Entry point for ``uvicorn --factory autoragdoll.service.app:app_factory`` (settings from env)."""
    return create_app(Settings())
