"""Annotated dependency aliases: settings, job store, storage, queue, and job lookup."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import Depends, Path, Request

from autoragdoll.service.api.errors import ProblemError
from autoragdoll.service.jobstore import JobRecord, JobStore, is_job_id
from autoragdoll.service.problems import problem
from autoragdoll.service.queue import JobQueue
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import Storage


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> JobStore:
    return request.app.state.store


def get_storage(request: Request) -> Storage:
    return request.app.state.storage


def get_queue(request: Request) -> JobQueue:
    return request.app.state.queue


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
StorageDep = Annotated[Storage, Depends(get_storage)]
QueueDep = Annotated[JobQueue, Depends(get_queue)]
JobId = Annotated[str, Path(description="Job id (32 hex digits).")]


def load_job(store: JobStore, job_id: str) -> JobRecord:
    """The job, or a 404 problem for a malformed, unknown or expired id."""
    job = store.get(job_id) if is_job_id(job_id) else None
    if job is None or (job.expires_at is not None and job.expires_at < time.time()):
        raise ProblemError(problem("not-found", f"no job with id {job_id!r}"))
    return job


def current_job(job_id: JobId, store: StoreDep) -> JobRecord:
    return load_job(store, job_id)


JobDep = Annotated[JobRecord, Depends(current_job)]
