"""/v1/jobs: submit, read, list, cancel or delete jobs."""

from __future__ import annotations

import hashlib
import logging
import time
from typing import Annotated, BinaryIO

from fastapi import APIRouter, File, Form, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool

from autoragdoll.service.api.deps import JobDep, QueueDep, SettingsDep, StorageDep, StoreDep, load_job
from autoragdoll.service.api.errors import ProblemError, problem_responses
from autoragdoll.service.api.schemas import JobList, JobPublic, JobStatus, job_path, job_public
from autoragdoll.service.jobstore import (
    CANCELED,
    FAILED,
    QUEUED,
    UNFINISHED,
    JobRecord,
    is_job_id,
    new_job_id,
)
from autoragdoll.service.problems import problem, service_error
from autoragdoll.service.storage import input_name
from autoragdoll.service.validation import check_filename, check_mesh_upload, parse_options

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
log = logging.getLogger(__name__)
MAX_PAGE = 1000
OPTIONS_DESCRIPTION = "JSON object of PipelineOptions (see the ragdoll schema); omitted = defaults."


def etag_of(body: bytes) -> str:
    return '"' + hashlib.sha256(body).hexdigest()[:32] + '"'


def etag_matches(if_none_match: str | None, etag: str) -> bool:
    """RFC 9110 weak comparison of an If-None-Match list against ``etag``."""
    if not if_none_match:
        return False
    tags = [t.strip().removeprefix("W/") for t in if_none_match.split(",")]
    return "*" in tags or etag in tags


def job_headers(job: JobRecord, settings: SettingsDep) -> dict[str, str]:
    headers = {"Cache-Control": "no-cache"}
    if job.status in UNFINISHED:
        headers["Retry-After"] = str(settings.retry_after_s)
    return headers


def job_json_response(job: JobRecord, request: Request, settings: SettingsDep,
                      status_code: int = 200, extra: dict[str, str] | None = None) -> Response:
    """The job as JSON with ETag, answering 304 to a matching If-None-Match."""
    body = job_public(job).model_dump_json().encode()
    headers = {**job_headers(job, settings), "ETag": etag_of(body), **(extra or {})}
    if status_code == 200 and etag_matches(request.headers.get("if-none-match"), headers["ETag"]):
        return Response(status_code=304, headers=headers)
    return Response(body, status_code=status_code, media_type="application/json", headers=headers)


@router.post(
    "", status_code=202, response_model=JobPublic,
    responses=problem_responses(400, 413, 415, 422, 503),
    summary="Upload a mesh and queue a pipeline run",
)
async def create_job(
    request: Request,
    file: Annotated[UploadFile, File(description="Mesh file: obj, stl, ply, off, glb, gltf.")],
    settings: SettingsDep, store: StoreDep, storage: StorageDep, queue: QueueDep,
    options: Annotated[str | None, Form(description=OPTIONS_DESCRIPTION)] = None,
) -> Response:
    filename = check_filename(file.filename)
    opts = parse_options(options)
    data = await file.read(settings.max_upload_bytes + 1)
    if len(data) > settings.max_upload_bytes:
        raise ProblemError(problem("content-too-large",
                                   f"file exceeds the {settings.max_upload_bytes}-byte limit"))
    fmt = await run_in_threadpool(check_mesh_upload, data, filename)
    job = JobRecord(id=new_job_id(), status=QUEUED, filename=filename, file_type=fmt,
                    size=len(data), options=opts.model_dump(mode="json"), created_at=time.time())
    del data  # the input is streamed into the storage from the spooled upload
    await file.seek(0)
    await run_in_threadpool(_accept, job, file.file, store, storage, queue, settings)
    return job_json_response(store.get(job.id) or job, request, settings, status_code=202,
                             extra={"Location": job_path(job.id)})


def _accept(job: JobRecord, upload: BinaryIO, store: StoreDep, storage: StorageDep, queue: QueueDep,
            settings: SettingsDep) -> None:
    """Store the input, record the job, enqueue it; a job that cannot be enqueued fails.

    When the record cannot be written the input is deleted again (the orphan sweep of
    :mod:`autoragdoll.service.retention` catches what a crash between the two steps leaves)."""
    storage.put_file(job.id, input_name(job.file_type), upload)
    try:
        store.create(job)
    except Exception as exc:  # store down: no job exists, so neither may its input
        log.exception("recording job %s failed", job.id)
        storage.delete(job.id)
        raise ProblemError(problem("store-unavailable", "the job store is unreachable"),
                           {"Retry-After": str(settings.retry_after_s)}) from exc
    try:
        queue.enqueue(job.id)
    except Exception as exc:  # broker down: the job must not stay queued forever
        log.exception("enqueue of %s failed", job.id)
        now = time.time()
        store.update(job.id, expect={QUEUED}, changes={
            "status": FAILED, "finished_at": now, "expires_at": now + settings.retention_s,
            "error": service_error("queue-unavailable", f"{type(exc).__name__}: {exc}")})
        raise ProblemError(problem("queue-unavailable", "the job queue is unreachable"),
                           {"Retry-After": str(settings.retry_after_s)}) from exc


@router.get("/{job_id}", response_model=JobPublic, responses={
    304: {"description": "Not modified (If-None-Match)"}, **problem_responses(404)},
    summary="Job status, progress, timings, error and artifact links")
def get_job(job: JobDep, request: Request, settings: SettingsDep) -> Response:
    return job_json_response(job, request, settings)


@router.get("", response_model=JobList, responses=problem_responses(422),
            summary="List jobs, newest first")
def list_jobs(
    store: StoreDep, settings: SettingsDep,
    status: Annotated[JobStatus | None, Query(description="Only jobs in this state.")] = None,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page.")] = None,
    limit: Annotated[int | None, Query(ge=1, le=MAX_PAGE)] = None,
) -> JobList:
    if cursor is not None and not is_job_id(cursor):
        raise ProblemError(problem("invalid-request", f"cursor must be a job id, got {cursor!r}"))
    size = limit or settings.page_size
    now = time.time()
    page = store.list(status=status, cursor=cursor, limit=size)
    records = [j for j in page if j.expires_at is None or j.expires_at >= now]
    # The cursor follows the store's page, so an expired (hidden) job never ends the listing.
    next_cursor = page[-1].id if len(page) == size else None
    links = {"self": "/v1/jobs"}
    if next_cursor:
        query = f"cursor={next_cursor}&limit={size}" + (f"&status={status}" if status else "")
        links["next"] = f"/v1/jobs?{query}"
    return JobList(items=[job_public(j) for j in records], next_cursor=next_cursor, links=links)


@router.delete("/{job_id}", status_code=200, response_model=JobPublic,
               responses={204: {"description": "Finished job and its files deleted"},
                          **problem_responses(404)},
               summary="Cancel an unfinished job, or delete a finished one with its files")
def delete_job(job: JobDep, request: Request, store: StoreDep, storage: StorageDep,
               settings: SettingsDep) -> Response:
    if job.status in UNFINISHED:
        now = time.time()
        canceled = store.update(job.id, expect=UNFINISHED, changes={
            "status": CANCELED, "finished_at": now, "expires_at": now + settings.retention_s})
        if canceled is not None:
            return job_json_response(canceled, request, settings)
        job = load_job(store, job.id)  # finished meanwhile: delete it like any finished job
    store.delete(job.id)
    storage.delete(job.id)
    return Response(status_code=204)
