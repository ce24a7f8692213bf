"""Response schemas, named by role, and the conversion of job records into them."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

from autoragdoll.pipeline.render import DEBUG_PICTURES, debug_artifact_name
from autoragdoll.service.jobstore import SUCCEEDED, JobRecord

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]

ARTIFACT_MEDIA_TYPES: dict[str, str] = {
    "rigged.glb": "model/gltf-binary",
    "preview.glb": "model/gltf-binary",
    "ragdoll.json": "application/json",
    "ragdoll.xml": "application/xml",
    "skeleton.json": "application/json",
    "timings.json": "application/json",
    "diagnostics.json": "application/json",
    # with the option debug_images:
    **{debug_artifact_name(stem): "image/png" for stem in DEBUG_PICTURES},
}


class Problem(BaseModel):
    """RFC 9457 problem details (extension members allowed)."""

    model_config = {"extra": "allow"}

    type: str = Field(description="Stable URI of the problem kind, e.g. "
                      "urn:autoragdoll:problem:unsupported-format")
    title: str
    status: int
    detail: str


class JobError(BaseModel):
    """Why a job failed: the same problem document the API would answer with."""

    type: str
    title: str
    status: int
    detail: str
    code: str
    stage: str
    limit: str | None = Field(None, description="For code resource-limit: which limit, "
                              "memory or cpu_time.")


class WebhookDelivery(BaseModel):
    """One attempt to announce the job's final state to a webhook receiver."""

    url: str
    event: str = Field(description="job.succeeded, job.failed or job.canceled.")
    attempt: int = Field(description="1 for the first try of this event.")
    at: datetime
    status_code: int | None = Field(description="The receiver's HTTP status, if it answered.")
    error: str | None = Field(description="Why the attempt failed; null when delivered.")
    delivered: bool


class ArtifactLink(BaseModel):
    name: str
    href: str
    media_type: str
    size: int
    etag: str


class JobPublic(BaseModel):
    """A job as clients see it."""

    id: str
    status: JobStatus
    filename: str
    format: str
    size: int = Field(description="Upload size in bytes.")
    options: dict[str, Any]
    stage: str | None = Field(description="Current (or last started) pipeline stage.")
    progress: float = Field(ge=0.0, le=1.0, description="Share of the pipeline done: finished "
                            "stages plus the running stage's reported fraction.")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    expires_at: datetime | None = Field(description="When a finished job and its files go.")
    attempts: int
    timings: dict[str, Any] | None = Field(description="Seconds per stage, once succeeded.")
    error: JobError | None
    artifacts: list[ArtifactLink]
    links: dict[str, str]
    tenant: str = Field(description="The tenant that submitted the job (\"\" in open mode).")
    callback_url: str | None = Field(description="Webhook URL of this job, if it has one.")
    webhook_deliveries: list[WebhookDelivery] = Field(
        description="Attempts to announce the final state, oldest first.")


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = Field(description="Pass as ?cursor= for the next page.")
    links: dict[str, str]


class Health(BaseModel):
    status: str
    checks: dict[str, str] = Field(default_factory=dict)


def _time(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, tz=UTC)


def job_path(job_id: str) -> str:
    return f"/v1/jobs/{job_id}"


def job_public(job: JobRecord) -> JobPublic:
    """The public view of a record."""
    artifacts = [
        ArtifactLink(name=name, href=f"{job_path(job.id)}/artifacts/{name}",
                     media_type=ARTIFACT_MEDIA_TYPES.get(name, "application/octet-stream"),
                     size=int(meta["size"]), etag=f'"{meta["sha256"]}"')
        for name, meta in sorted((job.artifacts or {}).items())
    ] if job.status == SUCCEEDED else []
    if job.status == SUCCEEDED:
        progress = 1.0
    elif job.stage_total:
        progress = min(1.0, (job.stage_index + job.stage_fraction) / job.stage_total)
    else:
        progress = 0.0
    return JobPublic(
        id=job.id, status=job.status, filename=job.filename, format=job.file_type, size=job.size,
        options=job.options, stage=job.stage, progress=progress,
        created_at=_time(job.created_at), started_at=_time(job.started_at),
        finished_at=_time(job.finished_at), expires_at=_time(job.expires_at),
        attempts=job.attempts, timings=job.timings,
        error=JobError(**job.error) if job.error else None,
        artifacts=artifacts, links={"self": job_path(job.id)},
        tenant=job.tenant, callback_url=job.callback_url,
        webhook_deliveries=[WebhookDelivery(**{**d, "at": _time(d["at"])})
                            for d in job.webhooks or []],
    )
