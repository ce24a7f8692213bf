"""The one configuration object of the service and the worker, read from ``AUTORAGDOLL_*``.

Imported by the API and by the Celery worker, so it must not import FastAPI or Celery.
Laptop defaults: data in ``./data``, no Redis (SQLite queue and job store in the data dir).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024
S3_MIN_PART_BYTES = 5 * MIB  # S3's smallest multipart part (all but the last)
S3_SCHEME = "s3://"
DEFAULT_RETENTION_S = 24 * 3600.0
DEFAULT_ORPHAN_GRACE_S = 3600.0
# Room left for multipart boundaries, headers and the options field on top of the file limit.
MULTIPART_OVERHEAD_BYTES = 256 * 1024
GIB = 1024 * MIB
# Not a setting: `serve` passes its pid to its worker, which dies with it (worker/lifeline.py).
SERVE_PID_ENV = "AUTORAGDOLL_SERVE_PID"
AUTO_MEMORY_MIN_BYTES = 2 * GIB
AUTO_MEMORY_MAX_BYTES = 8 * GIB


def physical_memory_bytes() -> int:
    """Physical memory of the machine (0 when the platform does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


class Settings(BaseSettings):
    """Deployment configuration; every field reads ``AUTORAGDOLL_<FIELD>`` from the env."""

    model_config = SettingsConfigDict(env_prefix="AUTORAGDOLL_", extra="ignore", frozen=True)

    data_dir: Path = Field(Path("data"), description="Inputs, artifacts and embedded queue/store.")
    redis_url: str | None = Field(
        None, description="Redis for broker and job store; unset = embedded SQLite mode."
    )
    artifact_store: str | None = Field(
        None, description="s3://BUCKET[/PREFIX] for inputs and artifacts; unset = DATA_DIR/jobs.",
    )
    s3_endpoint_url: str | None = Field(
        None, description="Endpoint of an S3-compatible server; unset = AWS S3.",
    )
    s3_region: str | None = Field(
        None, description="S3 region; unset = the AWS chain (AWS_DEFAULT_REGION), else us-east-1.",
    )
    s3_part_bytes: int = Field(
        8 * MIB, ge=S3_MIN_PART_BYTES, description="Multipart part size of large uploads to S3.",
    )
    key_prefix: str = Field("autoragdoll", description="Prefix of every Redis key.")
    queue: str = Field("autoragdoll", description="Celery queue name.")
    max_upload_bytes: int = Field(256 * MIB, ge=1, description="Largest accepted mesh file.")
    retention_s: float = Field(
        DEFAULT_RETENTION_S, gt=0, description="How long finished jobs and files are kept."
    )
    sweep_interval_s: float = Field(60.0, gt=0, description="Period of the expiry sweep.")
    orphan_grace_s: float = Field(
        DEFAULT_ORPHAN_GRACE_S, gt=0,
        description="Age after which job files without a job record are deleted.",
    )
    max_attempts: int = Field(3, ge=1, description="Deliveries of one job before it fails.")
    soft_time_limit_s: float = Field(300.0, gt=0, description="Pipeline soft time limit.")
    hard_time_limit_s: float = Field(330.0, gt=0, description="Worker hard kill limit.")
    visibility_timeout_s: float = Field(
        3600.0, gt=0, description="Redis redelivery timeout of unacknowledged tasks."
    )
    max_tasks_per_child: int = Field(100, ge=1, description="Recycle a pool process after this.")
    worker_concurrency: int = Field(1, ge=1, description="Pool processes of `serve`'s worker.")
    retry_after_s: int = Field(1, ge=1, description="Retry-After sent while a job is unfinished.")
    page_size: int = Field(50, ge=1, le=1000, description="Default page size of GET /v1/jobs.")
    cors_origins: list[str] = Field(
        default_factory=list, description='Allowed CORS origins, JSON list, e.g. ["*"].'
    )
    events_poll_s: float = Field(
        0.25, gt=0, le=60, description="How often an event stream reads the job store."
    )
    events_max_s: float = Field(
        300.0, gt=0, description="Longest life of one event stream (clients reconnect)."
    )
    host: str = Field("127.0.0.1", description="Bind address of `autoragdoll serve`.")
    port: int = Field(8000, ge=0, le=65535, description="Port of `autoragdoll serve`.")
    require_keys: bool = Field(
        False, description="Demand an API key even on loopback with no keys (no open mode).",
    )
    rate_limit_per_s: float = Field(
        20.0, gt=0, description="Requests per second one API key (or open-mode client) may make.",
    )
    rate_limit_burst: int = Field(
        60, ge=1, description="Requests one key may make at once before the rate applies.",
    )
    max_active_jobs_per_tenant: int = Field(
        100, ge=1, description="Queued plus running jobs one tenant may have (429 beyond).",
    )
    max_queue_depth: int = Field(
        1000, ge=1, description="Queued jobs of all tenants before submissions get 503.",
    )
    limit_retry_after_s: int = Field(
        5, ge=1, description="Retry-After sent with a 429 or 503 for a full queue.",
    )
    upload_deadline_s: float = Field(
        300.0, gt=0, description="Seconds a client has to send a whole request body (408 after).",
    )
    webhook_max_attempts: int = Field(
        6, ge=1, description="Delivery attempts of one webhook event before it is given up.",
    )
    webhook_backoff_s: float = Field(
        5.0, gt=0, description="Delay before the first webhook retry; doubles per attempt.",
    )
    webhook_timeout_s: float = Field(
        10.0, gt=0, description="Seconds a webhook receiver has to answer one delivery.",
    )
    webhook_allow_private: bool = Field(
        False, description="Allow webhooks to private, loopback and link-local addresses.",
    )
    max_vertices: int = Field(
        1_000_000, ge=3, description="Server ceiling of a mesh's vertices; options may only lower it.",
    )
    max_faces: int = Field(
        2_000_000, ge=1, description="Server ceiling of a mesh's faces; options may only lower it.",
    )
    memory_limit_mb: int | None = Field(
        None, ge=256,
        description="Address-space cap (RLIMIT_AS) of each job's pipeline process in MiB; unset = "
        "half the machine's memory per worker process, clamped to 2-8 GiB.",
    )
    cpu_limit_s: float = Field(600.0, gt=0, description="CPU-time cap of each job's pipeline process.")
    worker_blas_threads: int | None = Field(
        1, ge=1,
        description="Threads of each BLAS/OpenMP pool in a job's pipeline process; unset = the "
        "libraries' default (one per core), slower for the pipeline's small products on a busy machine.",
    )
    lease_s: float = Field(
        15.0, gt=0,
        description="A running job's claim lease, renewed by its worker; an expired claim is requeued.",
    )
    cancel_poll_s: float = Field(
        0.25, gt=0, le=5, description="How often a worker checks its running job for a cancel.",
    )
    log_level: str = Field("INFO", description="Log level of `serve`, the API and the worker.")
    log_format: Literal["json", "text"] = Field(
        "json", description="Log lines as JSON objects (job_id, stage, duration_s) or plain text."
    )
    test_stage_delay_s: float = Field(
        0.0, ge=0,
        description="TEST ONLY: seconds the worker sleeps before each stage (kill/cancel tests).",
    )
    test_publish_delay_s: float = Field(
        0.0, ge=0,
        description="TEST ONLY: seconds S3 storage waits between uploading a blob's temporary "
                    "key and publishing it (kill tests).",
    )

    @field_validator("artifact_store")
    @classmethod
    def _store_url(cls, value: str | None) -> str | None:
        if not value:
            return None
        bucket = value.removeprefix(S3_SCHEME).split("/", 1)[0]
        if not value.startswith(S3_SCHEME) or not bucket:
            raise ValueError(f"artifact_store must be s3://BUCKET[/PREFIX], got {value!r}")
        return value

    @property
    def s3_bucket(self) -> str:
        """Bucket of ``artifact_store``."""
        return (self.artifact_store or "").removeprefix(S3_SCHEME).split("/", 1)[0]

    @property
    def s3_prefix(self) -> str:
        """Key prefix of ``artifact_store`` ("" or ending in "/")."""
        rest = (self.artifact_store or "").removeprefix(S3_SCHEME).partition("/")[2].strip("/")
        return rest + "/" if rest else ""

    @model_validator(mode="after")
    def _limits_ordered(self) -> Settings:
        if not self.soft_time_limit_s < self.hard_time_limit_s < self.visibility_timeout_s:
            raise ValueError(
                "need soft_time_limit_s < hard_time_limit_s < visibility_timeout_s, got "
                f"{self.soft_time_limit_s} / {self.hard_time_limit_s} / {self.visibility_timeout_s}"
            )
        return self

    @property
    def memory_limit_bytes(self) -> int:
        """The pipeline process's address-space cap (``memory_limit_mb`` or the machine default)."""
        if self.memory_limit_mb is not None:
            return self.memory_limit_mb * MIB
        share = physical_memory_bytes() // 2 // self.worker_concurrency
        return int(min(max(share, AUTO_MEMORY_MIN_BYTES), AUTO_MEMORY_MAX_BYTES))

    @property
    def embedded(self) -> bool:
        """True when no Redis is configured: SQLite queue and store in ``data_dir``."""
        return not self.redis_url

    @property
    def broker_url(self) -> str:
        """Celery broker: Redis when configured, else kombu's SQLAlchemy transport on SQLite."""
        if self.redis_url:
            return self.redis_url
        return f"sqla+sqlite:///{(self.data_dir / 'broker.sqlite').resolve()}"

    @property
    def jobs_db(self) -> Path:
        """SQLite job store of embedded mode."""
        return self.data_dir / "jobs.sqlite"

    @property
    def storage_dir(self) -> Path:
        """Root of per-job input and artifact directories."""
        return self.data_dir / "jobs"

    @property
    def max_body_bytes(self) -> int:
        """Whole request-body limit of an upload (file limit plus multipart overhead)."""
        return self.max_upload_bytes + MULTIPART_OVERHEAD_BYTES
