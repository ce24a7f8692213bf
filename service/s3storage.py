""":class:`Storage` on an S3-compatible object store (AWS S3, SeaweedFS, MinIO), via boto3.

Layout: ``s3://BUCKET/PREFIX<job id>/<name>``. A blob is uploaded under the temporary key
``PREFIX<job id>/.tmp-<random>-<name>`` (one PUT, or a multipart upload above
``s3_part_bytes``; either way the object only exists once complete) and then published by a
server-side copy to its final key, so a listing or a GET never sees a partial object; a
writer killed in between leaves only a temp key, which :meth:`S3Storage.discard_partial`, a
job's deletion and the orphan sweep remove. Credentials come from boto3's standard chain
(``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``, profiles, instance roles).

Every failure to reach the store (connection refused, timeouts, 5xx, refused credentials,
a missing bucket that cannot be made) raises :class:`StorageUnavailable`; a missing blob
raises FileNotFoundError, as on the local directory.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import secrets
import time
from collections.abc import Iterator
from typing import Any, BinaryIO

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError

from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import (
    READ_CHUNK_BYTES,
    TEMP_PREFIX,
    StorageUnavailable,
    check_job_id,
    check_name,
)

log = logging.getLogger(__name__)
DEFAULT_REGION = "us-east-1"
CONNECT_TIMEOUT_S = 3.0
READ_TIMEOUT_S = 30.0
# botocore's "standard" retry mode: exponential backoff with jitter on throttling, 5xx and
# connection errors; 3 attempts ride out a blip without stalling a request for long.
MAX_ATTEMPTS = 3
TRANSFER_THREADS = 4
DELETE_BATCH = 1000  # most keys one DeleteObjects call takes
TEMP_TOKEN_BYTES = 6
_MISSING = {"NoSuchKey", "404", "NotFound"}
_NO_BUCKET = {"NoSuchBucket"}


@contextlib.contextmanager
def translated(what: str) -> Iterator[None]:
    """Map botocore errors to FileNotFoundError (missing key) or StorageUnavailable."""
    try:
        yield
    except ClientError as exc:
        code = str(exc.response.get("Error", {}).get("Code", ""))
        if code in _MISSING:
            raise FileNotFoundError(f"{what}: no such object") from exc
        raise StorageUnavailable(f"{what}: S3 answered {code or 'an error'}: {exc}") from exc
    except BotoCoreError as exc:
        raise StorageUnavailable(f"{what}: S3 store unreachable: {exc}") from exc


def make_client(settings: Settings, attempts: int = MAX_ATTEMPTS) -> Any:
    """A boto3 S3 client for the settings' endpoint and region (credentials: AWS chain)."""
    session = boto3.session.Session()
    region = settings.s3_region or session.region_name or DEFAULT_REGION
    config = Config(
        signature_version="s3v4", connect_timeout=CONNECT_TIMEOUT_S, read_timeout=READ_TIMEOUT_S,
        retries={"max_attempts": attempts, "mode": "standard"},
        # Path-style keys work on every S3-compatible server; AWS picks its own default.
        s3={"addressing_style": "path" if settings.s3_endpoint_url else "auto"},
    )
    return session.client("s3", endpoint_url=settings.s3_endpoint_url, region_name=region,
                           config=config)


class S3Storage:
    """:class:`autoragdoll.service.storage.Storage` on one bucket and key prefix."""

    def __init__(self, client: Any, bucket: str, prefix: str = "", *,
                 part_bytes: int = 8 * 1024 * 1024, probe_client: Any = None,
                 publish_delay_s: float = 0.0) -> None:
        self.client, self.bucket, self.prefix = client, bucket, prefix
        self.probe = probe_client or client
        self.publish_delay_s = publish_delay_s  # tests only: a window to kill a writer in
        self.transfer = TransferConfig(multipart_threshold=part_bytes,
                                       multipart_chunksize=part_bytes,
                                       max_concurrency=TRANSFER_THREADS)
        self._bucket_ok = False

    @classmethod
    def from_settings(cls, settings: Settings) -> S3Storage:
        return cls(make_client(settings), settings.s3_bucket, settings.s3_prefix,
                   part_bytes=settings.s3_part_bytes, probe_client=make_client(settings, 1),
                   publish_delay_s=settings.test_publish_delay_s)

    # keys ------------------------------------------------------------------------------
    def _job_prefix(self, job_id: str) -> str:
        return f"{self.prefix}{check_job_id(job_id)}/"

    def key(self, job_id: str, name: str) -> str:
        """Object key of a job's blob."""
        return self._job_prefix(job_id) + check_name(name)

    def _keys(self, prefix: str) -> Iterator[dict[str, Any]]:
        """Every object under ``prefix`` (ListObjectsV2 pages)."""
        self.ensure_bucket()
        with translated(f"list {prefix}"):
            pages = self.client.get_paginator("list_objects_v2").paginate(
                Bucket=self.bucket, Prefix=prefix)
            for page in pages:
                yield from page.get("Contents", [])

    # writing ---------------------------------------------------------------------------
    def ensure_bucket(self) -> None:
        """Create the bucket when it does not exist yet (checked once per process, one try),
        so a fresh store lists as empty instead of failing."""
        if self._bucket_ok:
            return
        with translated(f"bucket {self.bucket}"):
            try:
                self.probe.head_bucket(Bucket=self.bucket)
            except ClientError as exc:
                if str(exc.response.get("Error", {}).get("Code")) not in {"404", *_NO_BUCKET}:
                    raise
                self._create_bucket()
        self._bucket_ok = True

    def _create_bucket(self) -> None:
        region = self.probe.meta.region_name
        extra = ({} if region in (None, DEFAULT_REGION)
                 else {"CreateBucketConfiguration": {"LocationConstraint": region}})
        try:
            self.probe.create_bucket(Bucket=self.bucket, **extra)
            log.info("created bucket %s", self.bucket)
        except ClientError as exc:  # made meanwhile by another process
            if str(exc.response.get("Error", {}).get("Code")) not in {
                    "BucketAlreadyOwnedByYou", "BucketAlreadyExists"}:
                raise

    def put(self, job_id: str, name: str, data: bytes) -> None:
        self._publish(job_id, name, io.BytesIO(data), hashlib.sha256(data).hexdigest())

    def put_file(self, job_id: str, name: str, fileobj: BinaryIO) -> int:
        start = fileobj.tell()
        size = fileobj.seek(0, io.SEEK_END) - start
        fileobj.seek(start)
        self._publish(job_id, name, fileobj, None)
        return size

    def _publish(self, job_id: str, name: str, fileobj: BinaryIO, sha256: str | None) -> None:
        """Upload under a temp key, copy to the final key, delete the temp key."""
        final = self.key(job_id, name)
        temp = f"{self._job_prefix(job_id)}{TEMP_PREFIX}{secrets.token_hex(TEMP_TOKEN_BYTES)}-{name}"
        extra = {"Metadata": {"sha256": sha256}} if sha256 else {}
        self.ensure_bucket()
        with translated(f"upload {final}"):
            self.client.upload_fileobj(fileobj, self.bucket, temp, ExtraArgs=extra,
                                       Config=self.transfer)
            if self.publish_delay_s:
                time.sleep(self.publish_delay_s)
            self.client.copy({"Bucket": self.bucket, "Key": temp}, self.bucket, final,
                             Config=self.transfer)
            self.client.delete_object(Bucket=self.bucket, Key=temp)

    # reading ---------------------------------------------------------------------------
    def get(self, job_id: str, name: str) -> bytes:
        key = self.key(job_id, name)
        self.ensure_bucket()
        with translated(f"get {key}"):
            return bytes(self.client.get_object(Bucket=self.bucket, Key=key)["Body"].read())

    def etag(self, job_id: str, name: str) -> str:
        """The store's ETag of a blob (quoted, as S3 sends it)."""
        key = self.key(job_id, name)
        with translated(f"head {key}"):
            return str(self.client.head_object(Bucket=self.bucket, Key=key)["ETag"])

    def iter_range(self, job_id: str, name: str, start: int, end: int) -> Iterator[bytes]:
        """A ranged GET of the object (sent at once, so an unreachable store raises here),
        streamed in chunks."""
        key = self.key(job_id, name)
        self.ensure_bucket()
        with translated(f"get {key} bytes {start}-{end}"):
            body = self.client.get_object(Bucket=self.bucket, Key=key,
                                          Range=f"bytes={start}-{end}")["Body"]
        return _chunks(body, key)

    def names(self, job_id: str) -> list[str]:
        prefix = self._job_prefix(job_id)
        names = (o["Key"][len(prefix):] for o in self._keys(prefix))
        return sorted(n for n in names if n and "/" not in n and not n.startswith(TEMP_PREFIX))

    # cleaning --------------------------------------------------------------------------
    def discard_partial(self, job_id: str) -> None:
        prefix = self._job_prefix(job_id)
        temps = [o["Key"] for o in self._keys(prefix + TEMP_PREFIX)]
        self._delete_keys(temps)
        self._abort_uploads(prefix)

    def delete(self, job_id: str) -> None:
        prefix = self._job_prefix(job_id)
        self._delete_keys([o["Key"] for o in self._keys(prefix)])
        self._abort_uploads(prefix)

    def _delete_keys(self, keys: list[str]) -> None:
        for i in range(0, len(keys), DELETE_BATCH):
            batch = [{"Key": k} for k in keys[i:i + DELETE_BATCH]]
            with translated(f"delete {len(batch)} object(s)"):
                self.client.delete_objects(Bucket=self.bucket,
                                           Delete={"Objects": batch, "Quiet": True})

    def _abort_uploads(self, prefix: str) -> None:
        """Abort multipart uploads under ``prefix`` that a killed writer never completed."""
        with translated(f"list uploads {prefix}"):
            pages = self.client.get_paginator("list_multipart_uploads").paginate(
                Bucket=self.bucket, Prefix=prefix)
            uploads = [u for page in pages for u in page.get("Uploads", [])]
            for upload in uploads:
                self.client.abort_multipart_upload(Bucket=self.bucket, Key=upload["Key"],
                                                   UploadId=upload["UploadId"])

    def jobs_before(self, cutoff: float) -> list[str]:
        """Job ids whose newest object is older than ``cutoff`` (one listing of the prefix)."""
        newest: dict[str, float] = {}
        for obj in self._keys(self.prefix):
            job_id, sep, _ = obj["Key"][len(self.prefix):].partition("/")
            if sep and job_id.isalnum():
                stamp = obj["LastModified"].timestamp()
                newest[job_id] = max(stamp, newest.get(job_id, stamp))
        return sorted(j for j, t in newest.items() if t < cutoff)

    def ping(self) -> None:
        """Write and delete a small object (one try each, for /readyz): the store is
        reachable and writable."""
        self.ensure_bucket()
        key = f"{self.prefix}{TEMP_PREFIX}ping-{secrets.token_hex(TEMP_TOKEN_BYTES)}"
        with translated("ping"):
            self.probe.put_object(Bucket=self.bucket, Key=key, Body=b"")
            self.probe.delete_object(Bucket=self.bucket, Key=key)


def _chunks(body: Any, key: str) -> Iterator[bytes]:
    """The chunks of a GetObject body, closed at the end."""
    try:
        with translated(f"read {key}"):
            yield from body.iter_chunks(READ_CHUNK_BYTES)
    finally:
        body.close()
