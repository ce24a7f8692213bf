"""Thin Celery tasks: receive a job id, hand it to :mod:`autoragdoll.worker.runner`."""

from __future__ import annotations

import functools
import logging
from typing import Any

from celery import Task

from autoragdoll.service.jobstore import JobStore, open_store
from autoragdoll.service.queue import TASK_RUN_JOB
from autoragdoll.service.storage import Storage, StorageUnavailable, open_storage
from autoragdoll.worker import runner
from autoragdoll.worker.celery_app import app, settings

log = logging.getLogger(__name__)
STORAGE_RETRY_BASE_S = 1.0
STORAGE_RETRY_MAX_S = 10.0


@functools.cache
def _store() -> JobStore:
    return open_store(settings)


@functools.cache
def _storage() -> Storage:
    return open_storage(settings)


class JobTask(Task):
    """Base of the job task: a delivery that ends in an exception (the hard time limit
    killed its process, or an error escaped the runner) fails its job, which would
    otherwise stay ``running`` with no message left to finish it."""

    def on_failure(self, exc: BaseException, task_id: str, args: Any, kwargs: Any,
                   einfo: Any) -> None:
        job_id = str(args[0]) if args else ""
        try:
            outcome = runner.fail_unfinished(job_id, exc, store=_store(), settings=settings)
        except Exception:  # the store is unreachable too: the record keeps its last state
            log.exception("could not record the failure of job %s", job_id)
            return
        log.warning("job %s: %s after %s", job_id, outcome, type(exc).__name__)


@app.task(name=TASK_RUN_JOB, base=JobTask, acks_late=True, reject_on_worker_lost=True,
          ignore_result=True, bind=True, max_retries=None)
def run_job(self: Task, job_id: str) -> str:
    """Run one delivery of the job; the job store records everything. While the artifact
    store is unreachable the job goes back to queued and the task retries with backoff."""
    try:
        return runner.run_job(job_id, store=_store(), storage=_storage(), settings=settings)
    except StorageUnavailable as exc:
        delay = min(STORAGE_RETRY_BASE_S * 2 ** self.request.retries, STORAGE_RETRY_MAX_S)
        log.warning("job %s: artifact store unavailable (%s); retrying in %g s", job_id, exc, delay)
        raise self.retry(exc=exc, countdown=delay) from exc
