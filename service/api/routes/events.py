"""Server-Sent Events: one job's changes (``/v1/jobs/{id}/events``) and the changes of the
caller's newest jobs (``/v1/events``; an admin key sees every tenant's), so a dashboard
needs no polling. Polling stays valid.

The job store has no change feed, so each stream reads the store every
``events_poll_s`` seconds and sends a job only when its public JSON changed. Every stream
ends after ``events_max_s`` seconds (``EventSource`` reconnects by itself; ``retry`` tells
it when), and a per-job stream ends once the job is finished or gone.

Events: ``job`` (data: the job as ``GET /v1/jobs/{id}`` answers it), ``deleted`` (data:
``{"id": ...}``), and comment lines as keep-alives.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse

from autoragdoll.service.api.auth import Principal
from autoragdoll.service.api.deps import JobDep, PrincipalDep, SettingsDep, StoreDep
from autoragdoll.service.api.errors import problem_responses
from autoragdoll.service.api.schemas import job_public
from autoragdoll.service.jobstore import FINAL, JobRecord, JobStore
from autoragdoll.service.settings import Settings

router = APIRouter(tags=["events"])
EVENT_STREAM = "text/event-stream"
RECONNECT_MS = 1000
KEEPALIVE_S = 15.0
STREAM_HEADERS = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
MAX_WATCHED = 1000
# One event of the stream (schemathesis and OpenAPI 3.2 read the schema per event).
EVENT_SCHEMA = {
    "type": "object", "required": ["event", "data"],
    "properties": {
        "event": {"type": "string", "enum": ["job", "deleted"]},
        "data": {"type": "string", "contentMediaType": "application/json",
                 "description": "`job`: the job as GET /v1/jobs/{id} returns it; "
                                "`deleted`: {\"id\": ...}."},
        "id": {"type": "string"},
    },
}
_STREAM_DOC: dict[int | str, dict[str, Any]] = {200: {
    "description": "An event stream (text/event-stream) of `job` and `deleted` events; comment "
                   "lines keep the connection alive.",
    "content": {EVENT_STREAM: {"schema": EVENT_SCHEMA}}}}


def sse(event: str, data: str, event_id: str | None = None) -> bytes:
    """One event in the text/event-stream format (``data`` holds no newline: compact JSON)."""
    head = f"id: {event_id}\n" if event_id else ""
    return f"{head}event: {event}\ndata: {data}\n\n".encode()


def _job_json(job: JobRecord) -> str:
    return job_public(job).model_dump_json()


class _Clock:
    """When a stream must send a keep-alive, and when it ends."""

    def __init__(self, max_s: float) -> None:
        self.start = self.sent = time.monotonic()
        self.max_s = max_s

    def over(self) -> bool:
        return time.monotonic() - self.start >= self.max_s

    def keepalive_due(self) -> bool:
        now = time.monotonic()
        due = now - self.sent >= KEEPALIVE_S
        if due:
            self.sent = now
        return due


async def _ticks(request: Request, settings: Settings, max_s: float | None) -> AsyncIterator[bool]:
    """Yield once per poll (True when a keep-alive is due) until the client leaves or time is up."""
    clock = _Clock(min(max_s or settings.events_max_s, settings.events_max_s))
    while not clock.over() and not await request.is_disconnected():
        yield clock.keepalive_due()
        await asyncio.sleep(settings.events_poll_s)


async def _job_stream(request: Request, store: JobStore, settings: Settings, job_id: str,
                      max_s: float | None) -> AsyncIterator[bytes]:
    yield f"retry: {RECONNECT_MS}\n\n".encode()
    last = ""
    async for keepalive in _ticks(request, settings, max_s):
        job = await run_in_threadpool(store.get, job_id)
        if job is None:
            yield sse("deleted", json.dumps({"id": job_id}))
            return
        body = _job_json(job)
        if body != last:
            last = body
            yield sse("job", body, event_id=f"{job_id}:{job.status}:{job.stage_index}")
            if job.status in FINAL:
                return
        elif keepalive:
            yield b": keep-alive\n\n"


async def _jobs_stream(request: Request, store: JobStore, settings: Settings, limit: int,
                       max_s: float | None, principal: Principal) -> AsyncIterator[bytes]:
    yield f"retry: {RECONNECT_MS}\n\n".encode()
    seen: dict[str, str] = {}
    tenant = None if principal.admin else principal.tenant
    async for keepalive in _ticks(request, settings, max_s):
        page = await run_in_threadpool(store.list, status=None, cursor=None, limit=limit,
                                       tenant=tenant)
        now = time.time()
        jobs = {j.id: j for j in page
                if principal.sees(j) and (j.expires_at is None or j.expires_at >= now)}
        sent = False
        for job in sorted(jobs.values(), key=lambda j: j.id):
            body = _job_json(job)
            if seen.get(job.id) != body:
                seen[job.id] = body
                sent = True
                yield sse("job", body)
        gone = [i for i in seen if i not in jobs]
        if gone:
            still = await run_in_threadpool(store.known, gone)
            for job_id in gone:
                del seen[job_id]
                if job_id not in still:  # deleted or expired, not merely off the page
                    sent = True
                    yield sse("deleted", json.dumps({"id": job_id}))
        if keepalive and not sent:
            yield b": keep-alive\n\n"


MaxSeconds = Annotated[float | None, Query(gt=0, description="End the stream after this many "
                                           "seconds (capped by the server's events_max_s).")]


@router.get("/v1/jobs/{job_id}/events", response_class=StreamingResponse,
            responses={**_STREAM_DOC, **problem_responses(404, 422)},
            summary="Server-Sent Events of one job: its state on every change, until it finishes")
async def job_events(job: JobDep, request: Request, store: StoreDep, settings: SettingsDep,
                     max_s: MaxSeconds = None) -> StreamingResponse:
    return StreamingResponse(_job_stream(request, store, settings, job.id, max_s),
                             media_type=EVENT_STREAM, headers=STREAM_HEADERS)


@router.get("/v1/events", response_class=StreamingResponse, responses={**_STREAM_DOC,
            **problem_responses(422)},
            summary="Server-Sent Events of the newest jobs: each job when it appears or changes, "
                    "and its deletion")
async def jobs_events(request: Request, store: StoreDep, settings: SettingsDep, principal: PrincipalDep,
                      limit: Annotated[int, Query(ge=1, le=MAX_WATCHED, description=
                                                  "How many of the newest jobs to watch.")] = 50,
                      max_s: MaxSeconds = None) -> StreamingResponse:
    return StreamingResponse(_jobs_stream(request, store, settings, limit, max_s, principal),
                             media_type=EVENT_STREAM, headers=STREAM_HEADERS)
