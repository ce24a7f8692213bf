"""What one task delivery does with a job id: claim, load, run the pipeline, store, finish.

The pipeline itself runs in a resource-limited child process (:mod:`autoragdoll.worker.sandbox`);
this process keeps the store and storage, records progress, renews the claim's lease and
kills the child on a cancel. Every state change is a compare-and-set on the job store, so a
redelivered or duplicated task is harmless: a finished job is left alone, a live claim is
left to its worker, a newer claim supersedes an older one within ``cancel_poll_s``, and
artifacts are overwritten atomically with identical bytes.
"""

from __future__ import annotations

import hashlib
import logging
import os
import secrets
import socket
import time
from typing import Any

from celery.exceptions import SoftTimeLimitExceeded, TimeLimitExceeded

from autoragdoll.pipeline.errors import Canceled, PipelineError
from autoragdoll.pipeline.options import PipelineOptions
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
from autoragdoll.service.logs import job_context
from autoragdoll.service.problems import error_record, is_disk_full, service_error
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import Storage, StorageUnavailable, input_name
from autoragdoll.worker.sandbox import ChildFailed, Limits, Progress, run_isolated

log = logging.getLogger(__name__)
TOKEN_BYTES = 8
PROGRESS_WRITE_INTERVAL_S = 0.2
LEASE_RENEWALS = 3  # renewals per lease period
# Failure stages outside the pipeline: taking the job, reading its input.
CLAIM_STAGE, LOAD_STAGE = "claim", "load-input"
log = logging.getLogger("autoragdoll.worker")


class Superseded(Exception):
    """A newer delivery of the same job claimed it; this run stops quietly."""


def worker_name() -> str:
    """host:pid of this process, recorded on the job for diagnosis."""
    return f"{socket.gethostname()}:{os.getpid()}"


def run_job(job_id: str, *, store: JobStore, storage: Storage, settings: Settings) -> str:
    """Run one delivery of ``job_id``; returns the outcome (for logs and tests). Every log
    record of the delivery, the pipeline's own included, carries the job id."""
    with job_context(job_id):
        return _deliver(job_id, store=store, storage=storage, settings=settings)


def _deliver(job_id: str, *, store: JobStore, storage: Storage, settings: Settings) -> str:
    job = store.get(job_id)
    if job is None:
        return "missing"
    if job.status in FINAL:
        return "already-" + job.status
    if job.status == RUNNING and claim_is_live(job, time.time()):
        return "claimed-elsewhere"  # a live worker runs it; lease recovery covers its death
    if job.attempts >= settings.max_attempts:
        detail = (f"the worker died during each of {job.attempts} attempts "
                  "(crash or hard time limit); giving up")
        _finish(store, job_id, None, settings, status=FAILED,
                error=service_error("worker-lost", detail, stage=job.stage or CLAIM_STAGE))
        return "gave-up"
    token = secrets.token_hex(TOKEN_BYTES)
    now = time.time()
    claimed = store.update(
        job_id, expect={job.status}, token=job.token if job.status == RUNNING else None,
        new_attempt=True,
        changes={"status": RUNNING, "token": token, "worker": worker_name(),
                 "started_at": job.started_at or now, "stage": None, "stage_index": 0,
                 "stage_fraction": 0.0, "lease_until": now + settings.lease_s},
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
        "status": QUEUED, "token": "", "stage": None, "stage_index": 0, "stage_fraction": 0.0,
        "lease_until": None, "attempts": max(job.attempts - 1, 0)})


def claim_is_live(job: JobRecord, now: float) -> bool:
    """True while a running job's claim holds: its lease has not lapsed and, when its
    worker is a process on this host, that process is alive."""
    if job.lease_until is not None and job.lease_until < now:
        return False
    host, _, pid = job.worker.rpartition(":")
    if host == socket.gethostname() and pid.isdigit():
        return _pid_alive(int(pid))
    return job.lease_until is not None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def limits_of(settings: Settings) -> Limits:
    """The pipeline process's resource caps from the settings."""
    return Limits(memory_bytes=settings.memory_limit_bytes, cpu_s=settings.cpu_limit_s,
                  blas_threads=settings.worker_blas_threads)


def capped_options(options: PipelineOptions, settings: Settings) -> PipelineOptions:
    """The options with max_vertices / max_faces no higher than the server's ceilings."""
    return options.model_copy(update={
        "max_vertices": min(options.max_vertices, settings.max_vertices),
        "max_faces": min(options.max_faces, settings.max_faces)})


def _execute(job: JobRecord, token: str, *, store: JobStore, storage: Storage,
             settings: Settings) -> str:
    storage.discard_partial(job.id)
    monitor = ClaimMonitor(job.id, token, store, settings)
    try:
        data = storage.get(job.id, input_name(job.file_type))
        options = capped_options(PipelineOptions.model_validate(job.options), settings)
        result = run_isolated(data, job.file_type, options, limits=limits_of(settings),
                              on_progress=monitor.progress, watch=monitor.watch,
                              poll_s=settings.cancel_poll_s,
                              stage_delay_s=settings.test_stage_delay_s)
        del data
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
    except ChildFailed as exc:  # the pipeline's typed error, a resource limit, or a crash
        _finish(store, job.id, token, settings, status=FAILED, error=exc.record,
                timings={"resources": exc.usage.to_dict()})
        return "failed"
    except Exception as exc:  # every failure becomes the job's typed error record
        where = monitor.stage or LOAD_STAGE
        _log_failure(job.id, exc)
        _finish(store, job.id, token, settings, status=FAILED,
                error=error_record(exc, stage=where, job_id=job.id))
        return "failed"
    monitor.renew()
    try:
        artifacts = _store_artifacts(job.id, result.artifacts, storage, monitor)
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        _finish(store, job.id, token, settings, status=FAILED, error=service_error(
            "insufficient-storage", f"the artifacts could not be stored: {exc}", stage="export"))
        return "failed"
    timings = {**result.timings, "resources": result.usage.to_dict()}
    done = _finish(store, job.id, token, settings, status=SUCCEEDED, artifacts=artifacts,
                   timings=timings)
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
    if not timed_out:
        _log_failure(job_id, exc)
    error = (time_limit_error(settings, stage=where) if timed_out
             else error_record(exc, stage=where, job_id=job_id))
    done = _finish(store, job_id, job.token, settings, status=FAILED, error=error)
    return ("time-limit" if timed_out else "failed") if done else "left-alone"


def _log_failure(job_id: str, exc: BaseException) -> None:
    """Log a job's failure: a pipeline error by its code, anything else with its traceback
    (the job record only says that the log has the details)."""
    if isinstance(exc, PipelineError):
        log.info("job %s failed: %s: %s", job_id, exc.code, exc.detail,
                 extra={"job_id": job_id, "stage": exc.stage, "error": exc.code})
    else:
        log.error("job %s failed with an internal error", job_id, exc_info=exc,
                  extra={"job_id": job_id, "error": "internal-error"})


class ClaimMonitor:
    """The parent side of a running attempt: records progress, renews the claim's lease,
    and stops the run (by raising) once the job is canceled or claimed by another attempt.

    Store errors here (an outage) are logged and ridden out: the run goes on, and a lease
    that lapses meanwhile lets recovery requeue the job."""

    def __init__(self, job_id: str, token: str, store: JobStore, settings: Settings) -> None:
        self.job_id, self.token, self.store, self.settings = job_id, token, store, settings
        self.stage: str | None = None
        self.moved = False  # a fraction of the current stage was recorded
        self.failing = False
        self.last_write = 0.0
        self.last_lease = time.monotonic()

    def progress(self, p: Progress) -> None:
        """Record a stage change and the stage's first fraction at once (a fast stage still
        shows that it moves), later fractions at most every 0.2 s."""
        now = time.monotonic()
        first_fraction = bool(p.fraction) and not self.moved
        if (p.stage == self.stage and not first_fraction
                and now - self.last_write < PROGRESS_WRITE_INTERVAL_S):
            return
        self.moved = p.stage == self.stage and bool(p.fraction)
        self.stage = p.stage
        self._write({"stage": p.stage, "stage_index": p.index, "stage_total": p.total,
                     "stage_fraction": p.fraction})

    def watch(self) -> None:
        """Check for a cancel or a newer claim; renew the lease when a third of it is gone."""
        try:
            job = self.store.get(self.job_id)
        except SoftTimeLimitExceeded:
            raise
        except Exception as exc:  # an outage: keep computing
            self._outage("read the job", exc)
            return
        self._check(job)
        if time.monotonic() - self.last_lease >= self.settings.lease_s / LEASE_RENEWALS:
            self.renew()

    def renew(self) -> None:
        """Extend the claim's lease."""
        self._write({})

    def _write(self, changes: dict[str, Any]) -> None:
        lease = {"lease_until": time.time() + self.settings.lease_s}
        try:
            done = self.store.update(self.job_id, expect={RUNNING}, token=self.token,
                                     changes={**changes, **lease})
        except SoftTimeLimitExceeded:
            raise
        except Exception as exc:  # an outage (or a full disk): keep computing
            self._outage("record progress", exc)
            return
        self.failing = False
        self.last_write = self.last_lease = time.monotonic()
        if done is None:
            self._check(self.store.get(self.job_id))

    def _outage(self, what: str, exc: Exception) -> None:
        """Log the first store error of a streak with its traceback, the rest briefly."""
        if self.failing:
            log.debug("job %s: could not %s: %s", self.job_id, what, exc)
            return
        self.failing = True
        log.warning("job %s: could not %s; the run goes on", self.job_id, what, exc_info=True)

    def _check(self, job: JobRecord | None) -> None:
        if job is None or job.status == CANCELED:
            raise Canceled("the job was canceled", stage=self.stage or "unknown")
        if job.status != RUNNING or job.token != self.token:
            raise Superseded(self.job_id)


def _store_artifacts(job_id: str, artifacts: dict[str, bytes], storage: Storage,
                     monitor: ClaimMonitor) -> dict[str, dict[str, Any]]:
    """Write every artifact atomically (renewing the claim between writes); returns
    name -> {size, sha256}."""
    out: dict[str, dict[str, Any]] = {}
    for name, data in sorted(artifacts.items()):
        storage.put(job_id, name, data)
        monitor.renew()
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
