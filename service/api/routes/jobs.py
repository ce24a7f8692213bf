"""/v1/jobs: submit, read, list, cancel or delete jobs."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from typing import Annotated, Any, BinaryIO

from fastapi import APIRouter, File, Form, Header, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool

from autoragdoll.service import audit, webhooks
from autoragdoll.service.api.auth import Principal, caps, over_cap
from autoragdoll.service.api.deps import (
    AccessDep,
    JobDep,
    PrincipalDep,
    QueueDep,
    SettingsDep,
    StorageDep,
    StoreDep,
    load_job,
)
from autoragdoll.service.api.errors import ProblemError, problem_responses
from autoragdoll.service.api.schemas import JobList, JobPublic, JobStatus, job_path, job_public
from autoragdoll.service.jobstore import (
    CANCELED,
    FAILED,
    QUEUED,
    UNFINISHED,
    JobRecord,
    OverCap,
    new_job_id,
)
from autoragdoll.service.problems import is_disk_full, problem, service_error
from autoragdoll.service.storage import StorageUnavailable, input_name
from autoragdoll.service.tenants import MAX_IDEMPOTENCY_KEY_CHARS, AccessStore, IdempotencyEntry
from autoragdoll.service.validation import (
    apply_ceilings,
    check_filename,
    check_mesh_upload,
    parse_options,
)

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
log = logging.getLogger(__name__)
MAX_PAGE = 1000
CURSOR_PATTERN = "^([0-9a-f]{32})?$"
CALLBACK_PATTERN = r"^(https?://[^\s/?#@]+([/?#]\S*)?)?$"
OPTIONS_DESCRIPTION = ("JSON object of PipelineOptions (see the ragdoll schema); omitted, empty "
                       "or null = defaults.")
CALLBACK_DESCRIPTION = ("Webhook URL called (signed, Standard Webhooks) when the job succeeds, "
                        "fails or is canceled.")
IDEMPOTENCY_DESCRIPTION = (
    "Client-chosen key (at most 255 printable ASCII characters). Resending the same key with "
    "the same request returns the job it created (200); with a different request, 422. Kept "
    "per tenant for the retention period.")
# A claimed Idempotency-Key whose job record is not yet written: the first request is still
# storing its upload for at most this long; after that the claim is taken as abandoned.
IDEMPOTENCY_IN_FLIGHT_S = 30.0
JOB_RESPONSE = {"description": "Job (an idempotent retry: the job it created)",
                "model": JobPublic}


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
    responses={200: JOB_RESPONSE, **problem_responses(400, 408, 409, 413, 415, 422, 429, 503,
                                                      507)},
    summary="Upload a mesh and queue a pipeline run",
)
async def create_job(
    request: Request,
    file: Annotated[UploadFile, File(description="Mesh file: obj, stl, ply, off, glb, gltf.")],
    settings: SettingsDep, store: StoreDep, storage: StorageDep, queue: QueueDep,
    access: AccessDep, principal: PrincipalDep,
    options: Annotated[str | None, Form(description=OPTIONS_DESCRIPTION)] = None,
    callback_url: Annotated[str | None, Form(description=CALLBACK_DESCRIPTION,
                                             pattern=CALLBACK_PATTERN)] = None,
    idempotency_key: Annotated[str | None, Header(description=IDEMPOTENCY_DESCRIPTION)] = None,
) -> Response:
    filename = check_filename(file.filename)
    opts = apply_ceilings(parse_options(options), max_vertices=settings.max_vertices,
                          max_faces=settings.max_faces)
    callback = _check_callback(callback_url, settings)
    key = _check_idempotency_key(idempotency_key)
    data = await file.read(settings.max_upload_bytes + 1)
    if len(data) > settings.max_upload_bytes:
        raise ProblemError(problem("content-too-large",
                                   f"file exceeds the {settings.max_upload_bytes}-byte limit"))
    fmt = await run_in_threadpool(check_mesh_upload, data, filename, opts)
    job = JobRecord(id=new_job_id(), status=QUEUED, filename=filename, file_type=fmt,
                    size=len(data), options=opts.model_dump(mode="json"), created_at=time.time(),
                    tenant=principal.tenant, key_id=principal.key_id, client=principal.client,
                    callback_url=callback)
    if key is not None:
        fingerprint = _fingerprint(data, filename, job.options, callback)
        prior = await run_in_threadpool(_claim, access, store, principal, key, fingerprint,
                                        job.id, settings)
        if prior is not None:
            return job_json_response(prior, request, settings, status_code=200, extra={
                "Location": job_path(prior.id), "Idempotent-Replayed": "true"})
    del data  # the input is streamed into the storage from the spooled upload
    await file.seek(0)
    try:
        await run_in_threadpool(_accept, job, file.file, store, storage, queue, settings)
    except BaseException:
        if key is not None:
            await run_in_threadpool(access.release_idempotency, principal.tenant, key, job.id)
        raise
    return job_json_response(store.get(job.id) or job, request, settings, status_code=202,
                             extra={"Location": job_path(job.id)})


def _check_callback(url: str | None, settings: SettingsDep) -> str | None:
    if url is None or not url.strip():
        return None
    try:
        return webhooks.check_url(url.strip(), allow_private=settings.webhook_allow_private)
    except webhooks.UnsafeTarget as exc:
        raise ProblemError(problem("invalid-callback-url", str(exc))) from exc


def _check_idempotency_key(key: str | None) -> str | None:
    if key is None:
        return None
    if not 1 <= len(key) <= MAX_IDEMPOTENCY_KEY_CHARS or not all(" " <= c <= "~" for c in key):
        raise ProblemError(problem("invalid-request", "Idempotency-Key must be 1 to "
                                   f"{MAX_IDEMPOTENCY_KEY_CHARS} printable ASCII characters"))
    return key


def _fingerprint(data: bytes, filename: str, options: dict[str, Any], callback: str | None) -> str:
    """What makes two submissions the same request: file bytes, name, options, callback."""
    digest = hashlib.sha256(data)
    digest.update(json.dumps([filename, options, callback], sort_keys=True).encode())
    return digest.hexdigest()


def _claim(access: AccessStore, store: StoreDep, principal: Principal, key: str,
           fingerprint: str, job_id: str, settings: SettingsDep) -> JobRecord | None:
    """Claim the Idempotency-Key for ``job_id``; the job an earlier identical request made
    (None: go ahead and create it), or a 422/409 problem."""
    entry = IdempotencyEntry(fingerprint=fingerprint, job_id=job_id, created_at=time.time())
    existing = access.claim_idempotency(principal.tenant, key, entry, settings.retention_s)
    if existing is None:
        return None
    if existing.fingerprint != fingerprint:
        raise ProblemError(problem(
            "idempotency-key-mismatch", "this Idempotency-Key was used for a different request "
            f"(job {existing.job_id}); use a new key for a new request"))
    prior = store.get(existing.job_id)
    if prior is not None:
        return prior
    if time.time() - existing.created_at < IDEMPOTENCY_IN_FLIGHT_S:
        raise ProblemError(problem("idempotency-key-in-use", "the first request with this "
                                   "Idempotency-Key is still being accepted"),
                           {"Retry-After": str(settings.retry_after_s)})
    access.replace_idempotency(principal.tenant, key, entry, settings.retention_s)  # job deleted
    return None


def _accept(job: JobRecord, upload: BinaryIO, store: StoreDep, storage: StorageDep,
            queue: QueueDep, settings: SettingsDep) -> None:
    """Store the input, record the job, enqueue it; a job that cannot be enqueued fails.

    The store enforces the admission limits atomically as it writes the record (the access
    middleware checked them once before the body arrived). When the record is not written
    the input is deleted again (the orphan sweep of :mod:`autoragdoll.service.retention`
    catches what a crash between the two steps leaves). A full disk answers 507 and leaves
    no job behind."""
    try:
        storage.put_file(job.id, input_name(job.file_type), upload)
    except StorageUnavailable:
        raise
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        storage.delete(job.id)
        raise _insufficient_storage(settings, "the upload could not be stored") from exc
    try:
        store.create(job, caps(settings))
    except OverCap as exc:  # the queue filled while the body arrived
        storage.delete(job.id)
        raise ProblemError(*over_cap(settings, exc)) from exc
    except Exception as exc:  # store down: no job exists, so neither may its input
        log.exception("recording job %s failed", job.id, extra={"job_id": job.id})
        storage.delete(job.id)
        if is_disk_full(exc):
            raise _insufficient_storage(settings, "the job could not be recorded") from exc
        raise ProblemError(problem("store-unavailable", "the job store is unreachable"),
                           {"Retry-After": str(settings.retry_after_s)}) from exc
    audit.job_changed(job, before=None, actor="api")
    try:
        queue.enqueue(job.id)
    except Exception as exc:  # broker down: the job must not stay queued forever
        log.exception("enqueue of %s failed", job.id, extra={"job_id": job.id})
        if is_disk_full(exc) and _withdraw(job.id, store, storage):
            raise _insufficient_storage(settings, "the job could not be queued") from exc
        now = time.time()
        failed = store.update(job.id, expect={QUEUED}, changes={
            "status": FAILED, "finished_at": now, "expires_at": now + settings.retention_s,
            "error": service_error("queue-unavailable", "the job queue was unreachable when "
                                   "the job was submitted", stage="enqueue")})
        if failed is not None:
            audit.job_changed(failed, before=QUEUED, actor="api")
        raise ProblemError(problem("queue-unavailable", "the job queue is unreachable"),
                           {"Retry-After": str(settings.retry_after_s)}) from exc


def _withdraw(job_id: str, store: StoreDep, storage: StorageDep) -> bool:
    """Delete a job that was never queued; False when even that fails."""
    try:
        store.delete(job_id)
    except Exception:  # the caller records it as failed instead
        log.exception("withdrawing job %s failed", job_id)
        return False
    storage.delete(job_id)
    return True


def _insufficient_storage(settings: SettingsDep, what: str) -> ProblemError:
    return ProblemError(problem("insufficient-storage", f"{what}: the server's disk is full; "
                                "nothing was kept, retry later"),
                        {"Retry-After": str(settings.retry_after_s)})


@router.get("/{job_id}", response_model=JobPublic, responses={
    304: {"description": "Not modified (If-None-Match)"}, **problem_responses(404)},
    summary="Job status, progress, timings, error and artifact links")
def get_job(job: JobDep, request: Request, settings: SettingsDep) -> Response:
    return job_json_response(job, request, settings)


@router.get("", response_model=JobList, responses=problem_responses(422),
            summary="List jobs, newest first (the caller's tenant; an admin key sees all)")
def list_jobs(
    store: StoreDep, settings: SettingsDep, principal: PrincipalDep,
    status: Annotated[JobStatus | None, Query(description="Only jobs in this state.")] = None,
    cursor: Annotated[str | None, Query(
        description="next_cursor of the previous page (a job id); empty = the first page.",
        pattern=CURSOR_PATTERN)] = None,
    limit: Annotated[int | None, Query(ge=1, le=MAX_PAGE)] = None,
) -> JobList:
    size = limit or settings.page_size
    now = time.time()
    page = store.list(status=status, cursor=cursor or None, limit=size,
                      tenant=None if principal.admin else principal.tenant)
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
               queue: QueueDep, access: AccessDep, principal: PrincipalDep,
               settings: SettingsDep) -> Response:
    if job.status in UNFINISHED:
        now = time.time()
        canceled = store.update(job.id, expect=UNFINISHED, changes={
            "status": CANCELED, "finished_at": now, "expires_at": now + settings.retention_s})
        if canceled is not None:
            audit.job_changed(canceled, before=job.status, actor="api", key_id=principal.key_id,
                              client=principal.client)
            _announce(canceled, queue, access)
            return job_json_response(canceled, request, settings)
        job = load_job(store, job.id, principal)  # finished meanwhile: delete it as finished
    store.delete(job.id)
    storage.delete(job.id)
    audit.job_changed(dataclasses.replace(job, status="deleted"), before=job.status, actor="api",
                      key_id=principal.key_id, client=principal.client)
    return Response(status_code=204)


def _announce(job: JobRecord, queue: QueueDep, access: AccessStore) -> None:
    """Queue the webhook delivery of a job the API itself finished (a cancel)."""
    try:
        if webhooks.has_targets(job, access):
            queue.enqueue_webhook(job.id)
    except Exception:  # the cancel stands; only its announcement is lost
        log.exception("could not queue the webhook of job %s", job.id)
