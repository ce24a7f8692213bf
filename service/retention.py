"""Retention: finished jobs and their files are deleted once ``expires_at`` has passed, and
files that no job record owns (an upload whose record was never written) after a grace period."""

from __future__ import annotations

import logging
import time

from autoragdoll.service.jobstore import JobStore
from autoragdoll.service.storage import Storage

SWEEP_BATCH = 500
log = logging.getLogger(__name__)


def sweep(store: JobStore, storage: Storage, *, now: float | None = None) -> int:
    """Delete every expired job record and its files; returns how many were removed."""
    moment = time.time() if now is None else now
    removed = 0
    while ids := store.expired(moment, SWEEP_BATCH):
        for job_id in ids:
            storage.delete(job_id)
            store.delete(job_id)
        removed += len(ids)
    if removed:
        log.info("retention sweep removed %d expired job(s)", removed)
    return removed


def sweep_orphans(store: JobStore, storage: Storage, *, grace_s: float,
                  now: float | None = None) -> int:
    """Delete the files of jobs untouched for ``grace_s`` seconds that have no job record;
    returns how many jobs' files were removed.

    The API stores an upload before it writes the record, so a young directory without a
    record is a submission in flight; the grace period leaves it alone.
    """
    cutoff = (time.time() if now is None else now) - grace_s
    candidates = storage.jobs_before(cutoff)
    removed = 0
    for i in range(0, len(candidates), SWEEP_BATCH):
        batch = candidates[i:i + SWEEP_BATCH]
        owned = store.known(batch)
        for job_id in batch:
            if job_id not in owned:
                storage.delete(job_id)
                removed += 1
    if removed:
        log.warning("orphan sweep removed the files of %d job(s) with no record", removed)
    return removed
