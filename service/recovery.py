"""Recovery of claims whose worker died: a running job's worker renews the claim's lease
(``lease_until``) while it computes; a job whose lease has lapsed (its worker, or the whole
deployment, was killed) is put back to ``queued`` and enqueued again.

The task message of a killed worker would come back only after the broker's visibility
timeout (an hour on Redis); this brings the job back within a lease period. Every change is
a compare-and-set on the claim's token, so several API processes recovering at once, or a
worker claiming meanwhile, requeue a job at most once. Imports neither FastAPI nor Celery.
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

from autoragdoll.service.jobstore import QUEUED, RUNNING, JobRecord, JobStore
from autoragdoll.service.settings import Settings

log = logging.getLogger(__name__)
SCAN_LIMIT = 100_000


class Enqueuer(Protocol):
    def enqueue(self, job_id: str) -> None:
        """Publish one run of the job."""


def lease_expiry(job: JobRecord, settings: Settings) -> float:
    """When the claim of a running job lapses (a record without a lease: its start plus the
    hard time limit plus one lease)."""
    if job.lease_until is not None:
        return float(job.lease_until)
    return float(job.started_at or job.created_at) + settings.hard_time_limit_s + settings.lease_s


def recover_lapsed_claims(store: JobStore, queue: Enqueuer, settings: Settings, *,
                          now: float | None = None) -> list[str]:
    """Requeue every running job whose claim has lapsed; returns their ids."""
    moment = time.time() if now is None else now
    recovered = []
    for job in store.list(status=RUNNING, cursor=None, limit=SCAN_LIMIT):
        if lease_expiry(job, settings) >= moment:
            continue
        queue.enqueue(job.id)  # first: a message without a requeued record is a no-op
        back = store.update(job.id, expect={RUNNING}, token=job.token or None, changes={
            "status": QUEUED, "lease_until": None, "stage_fraction": 0.0})
        if back is not None:
            recovered.append(job.id)
    if recovered:
        log.warning("requeued %d job(s) whose worker stopped renewing its claim: %s",
                    len(recovered), ", ".join(recovered))
    return recovered
