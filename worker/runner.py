"""What one task delivery does with a job id: claim, load, run the pipeline, store, finish.

Every state change is a compare-and-set on the job store, so a redelivered or duplicated
task is harmless: a finished job is left alone, a newer claim supersedes an older one at
the next stage boundary, and artifacts are overwritten atomically with identical bytes.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import socket
import time
from typing import Any

from celery.exceptions import SoftTimeLimitExceeded, TimeLimitExceeded

from autoragdoll.pipeline.errors import Canceled
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.service import audit
from autoragdoll.service.jobstore import (
    CANCELED,
    FAILED,
    FINAL,
    QUEUED,
    RUNNING,
    SUCCEEDED,
    UNFINISHED,
    JobRecord,
    JobStore,
)
from autoragdoll.service.problems import error_record, service_error
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import Storage, StorageUnavailable, input_name

TOKEN_BYTES = 8
# Failure stages outside the pipeline: taking the job, reading its input.
CLAIM_STAGE, LOAD_STAGE = "claim", "load-input"


class Superseded(Exception):
    """A newer delivery of the same job claimed it; this run stops quietly."""


def worker_name() -> str:
    """host:pid of this process, recorded on the job for diagnosis."""
    return f"{socket.gethostname()}:{os.getpid()}"


def run_job(job_id: str, *, store: JobStore, storage: Storage, settings: Settings) -> str:
    """Run one delivery of ``job_id``; returns the outcome (for logs and tests)."""
    job = store.get(job_id)
    if job is None:
        return "missing"
    if job.status in FINAL:
        return "already-" + job.status
    if job.attempts >= settings.max_attempts:
        detail = (f"the worker died during each of {job.attempts} attempts "
                  "(crash or hard time limit); giving up")
        _finish(store, job_id, None, settings, status=FAILED,
                error=service_error("worker-lost", detail, stage=job.stage or CLAIM_STAGE))
        return "gave-up"
    token = secrets.token_hex(TOKEN_BYTES)
    claimed = store.update(
        job_id, expect=UNFINISHED, new_attempt=True,
        changes={"status": RUNNING, "token": token, "worker": worker_name(),
                 "started_at": job.started_at or time.time(), "stage": None, "stage_index": 0},
    )
    if claimed is None:
        return "not-claimed"
    audit.job_changed(claimed, before=job.status, actor="worker")
    try:
        return _execute(claimed, token, store=store, storage=storage, settings=settings)
    except StorageUnavailable:
        _requeue(store, claimed, token)
        raise


def _requeue(store: JobStore, job: JobRecord, token: str) -> None:
    """Give a job back to the queue when the artifact store failed under it (not the job's
    fault, so the attempt does not count); the task retries it later."""
    store.update(job.id, expect={RUNNING}, token=token, changes={
        "status": QUEUED, "token": "", "stage": None, "stage_index": 0,
        "attempts": max(job.attempts - 1, 0)})


def _execute(job: JobRecord, token: str, *, store: JobStore, storage: Storage,
             settings: Settings) -> str:
    storage.discard_partial(job.id)
    try:
        data = storage.get(job.id, input_name(job.file_type))
        options = PipelineOptions.model_validate(job.options)
        hook = _progress_hook(job.id, token, store, settings)
        result = run_pipeline(MeshSource(data, job.file_type), options, progress=hook)
    except Superseded:
        return "superseded"
    except Canceled:
        _finish(store, job.id, token, settings, status=CANCELED)
        return "canceled"
    except StorageUnavailable:
        raise
    except SoftTimeLimitExceeded:
        cur = store.get(job.id)
        _finish(store, job.id, token, settings, status=FAILED,
                error=time_limit_error(settings, stage=(cur.stage if cur else None) or LOAD_STAGE))
        return "time-limit"
    except Exception as exc:  # every failure becomes the job's typed error record
        cur = store.get(job.id)
        where = (cur.stage if cur else None) or LOAD_STAGE
        _finish(store, job.id, token, settings, status=FAILED, error=error_record(exc, stage=where))
        return "failed"
    artifacts = _store_artifacts(job.id, result.artifacts, storage)
    done = _finish(store, job.id, token, settings, status=SUCCEEDED, artifacts=artifacts,
                   timings=dict(result.timings))
    return "succeeded" if done else "superseded"


def time_limit_error(settings: Settings, *, stage: str | None) -> dict[str, Any]:
    """Failure record of a run stopped by the soft or hard time limit."""
    return service_error("time-limit", f"the pipeline ran longer than "
                         f"{settings.soft_time_limit_s:g} s (hard limit "
                         f"{settings.hard_time_limit_s:g} s)", stage=stage)


def fail_unfinished(job_id: str, exc: BaseException, *, store: JobStore,
                    settings: Settings) -> str:
    """Fail a job that a delivery left running when it ended in ``exc`` (a time limit, or
    an error outside the pipeline); returns the outcome. A job that finished, or that a
    newer delivery claimed meanwhile, is left alone."""
    job = store.get(job_id)
    if job is None or job.status != RUNNING:
        return "left-alone"
    timed_out = isinstance(exc, (TimeLimitExceeded, SoftTimeLimitExceeded))
    where = job.stage or LOAD_STAGE
    error = (time_limit_error(settings, stage=where) if timed_out
             else error_record(exc, stage=where))
    done = _finish(store, job_id, job.token, settings, status=FAILED, error=error)
    return ("time-limit" if timed_out else "failed") if done else "left-alone"


def _progress_hook(job_id: str, token: str, store: JobStore, settings: Settings) -> Any:
    """Progress callback: record the stage; raise Canceled / Superseded at the boundary."""

    def hook(stage: str, index: int, total: int, fraction: float = 0.0) -> None:
        if settings.test_stage_delay_s and not fraction:
            time.sleep(settings.test_stage_delay_s)
        changes = {"stage": stage, "stage_index": index, "stage_total": total}
        if store.update(job_id, expect={RUNNING}, token=token, changes=changes) is not None:
            return
        current = store.get(job_id)
        if current is None or current.status == CANCELED:
            raise Canceled("the job was canceled", stage=stage)
        raise Superseded(job_id)

    return hook


def _store_artifacts(job_id: str, artifacts: dict[str, bytes], storage: Storage
                     ) -> dict[str, dict[str, Any]]:
    """Write every artifact atomically; returns name -> {size, sha256}."""
    out: dict[str, dict[str, Any]] = {}
    for name, data in sorted(artifacts.items()):
        storage.put(job_id, name, data)
        out[name] = {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    return out


def _finish(store: JobStore, job_id: str, token: str | None, settings: Settings, *, status: str,
            **changes: Any) -> bool:
    """Compare-and-set the final state (only from running under ``token``, or from any
    unfinished state when ``token`` is None)."""
    now = time.time()
    final = {"status": status, "finished_at": now, "expires_at": now + settings.retention_s,
             **changes}
    expect = {RUNNING} if token else UNFINISHED
    before = store.get(job_id) if token is None else None
    done = store.update(job_id, expect=expect, token=token, changes=final)
    if done is not None:
        audit.job_changed(done, before=before.status if before else RUNNING, actor="worker")
    return done is not None
