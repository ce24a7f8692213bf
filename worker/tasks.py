"""Thin Celery tasks: receive a job id, hand it to :mod:`autoragdoll.worker.runner`; and the
retrying delivery of a finished job's webhooks (:mod:`autoragdoll.service.webhooks`)."""

from __future__ import annotations

import functools
import logging
import time
from typing import Any

from celery import Task
from celery.signals import worker_process_init

from autoragdoll.service import webhooks
from autoragdoll.service.jobstore import JobStore, open_store
from autoragdoll.service.logs import job_context
from autoragdoll.service.queue import TASK_DELIVER_WEBHOOK, TASK_RUN_JOB
from autoragdoll.service.storage import Storage, StorageUnavailable, open_storage
from autoragdoll.service.tenants import AccessStore, open_access_store
from autoragdoll.worker import runner
from autoragdoll.worker.celery_app import MAIN_PID, app, settings
from autoragdoll.worker.lifeline import die_with_parent

log = logging.getLogger(__name__)
STORAGE_RETRY_BASE_S = 1.0
STORAGE_RETRY_MAX_S = 5.0


@functools.cache
def _store() -> JobStore:
    return open_store(settings)


@functools.cache
def _storage() -> Storage:
    return open_storage(settings)


@functools.cache
def _access() -> AccessStore:
    return open_access_store(settings, _store())


# Outcomes of a delivery that itself moved the job to its final state. A cancel is made, and
# announced, by the API (DELETE); the worker only stops the run.
FINISHING_OUTCOMES = frozenset({"succeeded", "failed", "time-limit", "gave-up"})


def announce(job_id: str, outcome: str) -> None:
    """Queue the webhook delivery when ``outcome`` finished the job and it has a target."""
    if outcome not in FINISHING_OUTCOMES:
        return
    try:
        job = _store().get(job_id)
        if job is not None and webhooks.has_targets(job, _access()):
            deliver_webhook.apply_async(args=[job_id], queue=settings.queue)
    except Exception:  # the job's result stands; only its announcement is lost
        log.exception("could not queue the webhook of job %s", job_id)


@worker_process_init.connect
def _pool_process_dies_with_worker(**_: Any) -> None:
    """A pool process never outlives the worker's main process (nor runs jobs unwatched)."""
    die_with_parent(MAIN_PID)


class JobTask(Task):
    """Base of the job task: a delivery that ends in an exception (the hard time limit
    killed its process, or an error escaped the runner) fails its job, which would
    otherwise stay ``running`` with no message left to finish it."""

    def on_failure(self, exc: BaseException, task_id: str, args: Any, kwargs: Any,
                   einfo: Any) -> None:
        job_id = str(args[0]) if args else ""
        with job_context(job_id):
            try:
                outcome = runner.fail_unfinished(job_id, exc, store=_store(), settings=settings)
            except Exception:  # the store is unreachable too: the record keeps its last state
                log.exception("could not record the failure of job %s", job_id)
                return
            log.warning("job %s: %s after %s", job_id, outcome, type(exc).__name__,
                        extra={"outcome": outcome})
            announce(job_id, outcome)


@app.task(name=TASK_RUN_JOB, base=JobTask, acks_late=True, reject_on_worker_lost=True,
          ignore_result=True, bind=True, max_retries=None)
def run_job(self: Task, job_id: str) -> str:
    """Run one delivery of the job; the job store records everything. While the artifact
    store is unreachable the job goes back to queued and the task retries with backoff."""
    with job_context(job_id):
        start = time.perf_counter()
        try:
            outcome = runner.run_job(job_id, store=_store(), storage=_storage(), settings=settings)
        except StorageUnavailable as exc:
            delay = min(STORAGE_RETRY_BASE_S * 2 ** self.request.retries, STORAGE_RETRY_MAX_S)
            log.warning("job %s: artifact store unavailable (%s); retrying in %g s", job_id, exc,
                        delay)
            raise self.retry(exc=exc, countdown=delay) from exc
        log.info("job %s: %s", job_id, outcome, extra={
            "outcome": outcome, "duration_s": round(time.perf_counter() - start, 6)})
        announce(job_id, outcome)
        return outcome


@app.task(name=TASK_DELIVER_WEBHOOK, bind=True, acks_late=True, ignore_result=True,
          max_retries=None)
def deliver_webhook(self: Task, job_id: str) -> int:
    """Deliver the job's final-state webhooks; retry the failed targets with exponential
    backoff up to ``webhook_max_attempts`` attempts. Returns how many targets still failed."""
    attempt = self.request.retries + 1
    failed = webhooks.deliver_pending(job_id, attempt, store=_store(), access=_access(),
                                      settings=settings)
    if failed and attempt < settings.webhook_max_attempts:
        delay = webhooks.backoff_s(settings, self.request.retries)
        log.warning("job %s: webhook attempt %d failed for %d target(s); retry in %.1f s",
                    job_id, attempt, len(failed), delay)
        raise self.retry(countdown=delay)
    if failed:
        log.error("job %s: webhook given up after %d attempts", job_id, attempt)
    return len(failed)
