"""/v1/jobs/{id}/artifacts/{name}: download results, with ETag and byte ranges."""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from fastapi.responses import StreamingResponse

from autoragdoll.service.api.deps import JobDep, SettingsDep, StorageDep
from autoragdoll.service.api.errors import ProblemError, problem_responses
from autoragdoll.service.api.routes.jobs import etag_matches
from autoragdoll.service.api.schemas import ARTIFACT_MEDIA_TYPES, JobError
from autoragdoll.service.jobstore import FAILED, SUCCEEDED, UNFINISHED
from autoragdoll.service.problems import problem

router = APIRouter(prefix="/v1/jobs/{job_id}/artifacts", tags=["artifacts"])
_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")
ARTIFACT_MAX_AGE_S = 3600
MAX_POSITION_DIGITS = 19
NAME_DESCRIPTION = "One of: " + ", ".join(ARTIFACT_MEDIA_TYPES)


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """(start, end) inclusive of a single ``bytes=`` range; None to send the whole file.

    Multiple ranges and malformed headers are ignored (RFC 9110 allows a full answer);
    an unsatisfiable range raises a 416 problem.
    """
    match = _RANGE.match(header.strip()) if header else None
    if match is None or match.group(0) == "bytes=-":
        return None
    first, last = (_position(g) for g in match.groups())
    if first is not None:
        start = first
        end = min(last, size - 1) if last is not None else size - 1
        if last is not None and last < start:
            return None
    else:
        assert last is not None
        start, end = max(0, size - last), size - 1
        if last == 0:
            start = size
    if start >= size:
        raise ProblemError(problem("http-error", f"range {header!r} is outside the {size}-byte file",
                                   status=416, title="Range not satisfiable"),
                           {"Content-Range": f"bytes */{size}"})
    return start, end


def _position(digits: str) -> int | None:
    """A byte position of a Range header; past MAX_POSITION_DIGITS digits it is only "huge"
    (no file is that long, and Python refuses to convert over 4,300 digits)."""
    if not digits:
        return None
    return int(digits) if len(digits) <= MAX_POSITION_DIGITS else 10**MAX_POSITION_DIGITS


@router.get(
    "/{name}",
    responses={200: {"description": "The artifact", "content": {
        "model/gltf-binary": {}, "application/json": {}, "application/xml": {},
        "image/png": {}}},
        206: {"description": "Partial content (Range)"},
        304: {"description": "Not modified (If-None-Match)"},
        **problem_responses(404, 409, 416, 422)},
    response_class=Response,
    summary="Download one artifact of a succeeded job",
)
def get_artifact(name: Annotated[str, Path(description=NAME_DESCRIPTION)], job: JobDep,
                 request: Request, storage: StorageDep, settings: SettingsDep) -> Response:
    if job.status != SUCCEEDED:
        raise _not_available(job.status, job.error, settings.retry_after_s)
    meta = (job.artifacts or {}).get(name)
    if meta is None or name not in ARTIFACT_MEDIA_TYPES:
        raise ProblemError(problem("not-found", f"job {job.id} has no artifact {name!r}"))
    size, etag = int(meta["size"]), f'"{meta["sha256"]}"'
    headers = {"ETag": etag, "Accept-Ranges": "bytes",
               "Cache-Control": f"private, max-age={ARTIFACT_MAX_AGE_S}",
               "Content-Disposition": f'attachment; filename="{name}"'}
    if etag_matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    if_range = request.headers.get("if-range")
    span = parse_range(request.headers.get("range"), size) if if_range in (None, etag) else None
    start, end = span or (0, size - 1)
    headers["Content-Length"] = str(end - start + 1)
    if span:
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    body = storage.iter_range(job.id, name, start, end) if size else iter([b""])
    return StreamingResponse(body, status_code=206 if span else 200, headers=headers,
                             media_type=ARTIFACT_MEDIA_TYPES[name])


def _not_available(status: str, error: dict[str, Any] | None, retry_after_s: int) -> ProblemError:
    """Why a job has no artifacts, always 409: not finished (with Retry-After), failed (the
    job's error record under ``error``), or canceled."""
    if status in UNFINISHED:
        return ProblemError(problem("job-not-finished", f"the job is {status}"),
                            {"Retry-After": str(retry_after_s)})
    if status == FAILED and error:
        return ProblemError(problem(
            "job-failed", f"the job failed at stage {error.get('stage', 'unknown')}: "
            f"{error.get('detail', '')}", error=JobError.model_validate(error).model_dump()))
    return ProblemError(problem("job-not-succeeded", f"the job is {status}"))
