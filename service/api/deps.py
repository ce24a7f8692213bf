"""Annotated dependency aliases: settings, job store, storage, queue, the caller, and the
lookup of a job the caller may see."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import Depends, Path, Request

from autoragdoll.service.api.auth import Principal
from autoragdoll.service.api.errors import ProblemError
from autoragdoll.service.jobstore import JobRecord, JobStore, is_job_id
from autoragdoll.service.problems import problem, reflect
from autoragdoll.service.queue import JobQueue
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import Storage
from autoragdoll.service.tenants import AccessStore


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> JobStore:
    return request.app.state.store


def get_storage(request: Request) -> Storage:
    return request.app.state.storage


def get_queue(request: Request) -> JobQueue:
    return request.app.state.queue


def get_access(request: Request) -> AccessStore:
    return request.app.state.access


def get_principal(request: Request) -> Principal:
    """The caller the access middleware admitted (it runs on every /v1/ path)."""
    principal = request.scope.get("state", {}).get("principal")
    if not isinstance(principal, Principal):
        raise ProblemError(problem("unauthorized", "send Authorization: Bearer <API key>"))
    return principal


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
StorageDep = Annotated[Storage, Depends(get_storage)]
QueueDep = Annotated[JobQueue, Depends(get_queue)]
AccessDep = Annotated[AccessStore, Depends(get_access)]
PrincipalDep = Annotated[Principal, Depends(get_principal)]
JobId = Annotated[str, Path(description="Job id (32 hex digits).")]


def load_job(store: JobStore, job_id: str, principal: Principal) -> JobRecord:
    """The job, or a 404 problem for a malformed, unknown or expired id, and for another
    tenant's job (which must look as if it did not exist)."""
    job = store.get(job_id) if is_job_id(job_id) else None
    if (job is None or (job.expires_at is not None and job.expires_at < time.time())
            or not principal.sees(job)):
        raise ProblemError(problem("not-found", f"no job with id {reflect(job_id)}"))
    return job


def current_job(job_id: JobId, store: StoreDep, principal: PrincipalDep) -> JobRecord:
    return load_job(store, job_id, principal)


JobDep = Annotated[JobRecord, Depends(current_job)]
