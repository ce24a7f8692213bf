"""The one mapping from errors to RFC 9457 problem documents.

Pipeline error classes map here once; the API answers with these documents and the worker
stores the same record as a failed job's ``error``. Imports neither FastAPI nor Celery.
"""

from __future__ import annotations

import errno
import sqlite3
from typing import Any

from autoragdoll.pipeline.errors import PipelineError

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_TYPE_PREFIX = "urn:autoragdoll:problem:"

# HTTP status of each pipeline error code (autoragdoll.pipeline.errors); any other is 422.
PIPELINE_STATUS: dict[str, int] = {
    "unsupported-format": 415,
    "unsupported-extension": 415,
    "mesh-too-large": 413,
    "canceled": 409,
}
PIPELINE_DEFAULT_STATUS = 422
INTERNAL_DETAIL = "internal error; the server log has the details"

# Failures that are not pipeline errors: code -> (title, HTTP status).
SERVICE_ERRORS: dict[str, tuple[str, int]] = {
    "time-limit": ("Job exceeded its time limit", 422),
    "worker-lost": ("Worker died on every attempt", 422),
    "resource-limit": ("Job exceeded a resource limit", 422),
    "pipeline-crashed": ("Pipeline process crashed", 422),
    "insufficient-storage": ("Insufficient storage", 507),
    "internal-error": ("Internal error", 500),
    "queue-unavailable": ("Job queue unavailable", 503),
    "store-unavailable": ("Job store unavailable", 503),
    "storage-unavailable": ("Artifact store unavailable", 503),
    "not-found": ("Not found", 404),
    "invalid-filename": ("Invalid file name", 400),
    "invalid-request": ("Invalid request", 422),
    "content-too-large": ("Upload too large", 413),
    "method-not-allowed": ("Method not allowed", 405),
    "job-not-finished": ("Job has not finished", 409),
    "job-not-succeeded": ("Job has no artifacts", 409),
    "job-failed": ("Job failed", 409),
    "not-ready": ("Service not ready", 503),
    "http-error": ("HTTP error", 400),
    "unauthorized": ("Missing or invalid API key", 401),
    "upload-timeout": ("Request body not received in time", 408),
    "rate-limited": ("Too many requests", 429),
    "too-many-active-jobs": ("Too many unfinished jobs", 429),
    "queue-full": ("Job queue is full", 503),
    "idempotency-key-mismatch": ("Idempotency-Key reused with a different request", 422),
    "idempotency-key-in-use": ("A request with this Idempotency-Key is in progress", 409),
    "invalid-callback-url": ("Invalid callback URL", 422),
}
# What reflected client input (ids, cursors) is cut to in a problem's detail.
MAX_REFLECTED_CHARS = 80


def reflect(value: str) -> str:
    """``value`` as it may be echoed in a detail: repr, cut to MAX_REFLECTED_CHARS."""
    text = repr(value)
    return text if len(text) <= MAX_REFLECTED_CHARS else text[:MAX_REFLECTED_CHARS] + "…"


def problem_type(code: str) -> str:
    """Stable problem ``type`` URI of an error code."""
    return PROBLEM_TYPE_PREFIX + code


def problem(code: str, detail: str, *, status: int | None = None, title: str | None = None,
            **extensions: Any) -> dict[str, Any]:
    """A problem document for a service-level error ``code`` (see SERVICE_ERRORS)."""
    default_title, default_status = SERVICE_ERRORS.get(code, ("Error", 400))
    return {
        "type": problem_type(code), "title": title or default_title,
        "status": status or default_status, "detail": detail, **extensions,
    }


# Stage of a failure that no pipeline stage owns (the service around the pipeline).
SERVICE_STAGE = "service"


def pipeline_status(exc: PipelineError) -> int:
    """The HTTP status of a pipeline error (see PIPELINE_STATUS)."""
    return PIPELINE_STATUS.get(exc.code, PIPELINE_DEFAULT_STATUS)


def error_record(exc: BaseException, *, stage: str | None = None,
                 job_id: str | None = None) -> dict[str, Any]:
    """Problem document of any exception: pipeline errors keep their code, title, stage and
    message; anything else is an internal error with a generic detail (log the traceback
    where this is called, with the job id: the detail names the job). ``stage`` names where
    the job was when a non-pipeline error (or a pipeline error with no stage) struck."""
    if isinstance(exc, PipelineError):
        where = exc.stage if exc.stage != "unknown" else (stage or SERVICE_STAGE)
        return {
            "type": problem_type(exc.code), "title": exc.title, "status": pipeline_status(exc),
            "detail": exc.detail, "code": exc.code, "stage": where,
        }
    if is_disk_full(exc):
        return service_error("insufficient-storage", f"{type(exc).__name__}: {exc}", stage=stage)
    named = f" (job {job_id})" if job_id else ""
    return service_error("internal-error", INTERNAL_DETAIL + named, stage=stage)


def is_disk_full(exc: BaseException) -> bool:
    """True for a write that failed for lack of space (ENOSPC, EDQUOT, SQLite's "full"),
    also when that error is the cause or context of ``exc``."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        if isinstance(cur, OSError) and cur.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if isinstance(cur, sqlite3.OperationalError) and (
                getattr(cur, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
                or "database or disk is full" in str(cur)):
            return True
        cur = cur.__cause__ or cur.__context__
    return False


def service_error(code: str, detail: str, *, stage: str | None = None) -> dict[str, Any]:
    """Failure record of a non-pipeline error, in the same shape as :func:`error_record`."""
    return {**problem(code, detail), "code": code, "stage": stage or SERVICE_STAGE}
