"""Blob storage of job inputs and artifacts, behind one small interface.

:class:`LocalStorage` keeps ``ROOT/<job id>/<name>`` files, each written to a temp file in the
same directory, fsynced and renamed into place, so a reader never sees a partial file and a
rerun overwrites atomically. :class:`S3Storage` keeps ``PREFIX<job id>/<name>`` objects in a
bucket of any S3-compatible store (``AUTORAGDOLL_ARTIFACT_STORE=s3://BUCKET[/PREFIX]``): each blob
is uploaded under a temporary key (one PUT, or a multipart upload when large) and published by
a server-side copy to its final name, so a reader never sees a partial object. A store that
cannot be reached raises :class:`StorageUnavailable` (an OSError) everywhere.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Protocol

from autoragdoll.service.atomic import TEMP_PREFIX, write_atomic, write_stream_atomic
from autoragdoll.service.settings import Settings

READ_CHUNK_BYTES = 256 * 1024
INPUT_NAME = "input"
PING_BYTES = 4096  # one page: enough to fail on a full disk


def input_name(file_type: str) -> str:
    """Storage name of a job's uploaded mesh (never the client's file name)."""
    return f"{INPUT_NAME}.{file_type}"


def check_job_id(job_id: str) -> str:
    """``job_id`` when it is alphanumeric (so it is safe as a directory or key part)."""
    if not job_id.isalnum():
        raise ValueError(f"job id must be alphanumeric, got {job_id!r}")
    return job_id


def check_name(name: str) -> str:
    """``name`` when it is a plain file name that is not a temp name."""
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise ValueError(f"blob name must be a plain file name, got {name!r}")
    return name


class StorageUnavailable(OSError):
    """The blob store cannot be reached (or answers with a server error) right now."""


class Storage(Protocol):
    """Per-job named blobs. Names are fixed by the service, never taken from a client."""

    def put(self, job_id: str, name: str, data: bytes) -> None:
        """Store ``data`` atomically under ``name`` (replacing any previous blob)."""

    def put_file(self, job_id: str, name: str, fileobj: BinaryIO) -> int:
        """Stream ``fileobj`` (from its current position) atomically into ``name``; returns
        the bytes written."""

    def get(self, job_id: str, name: str) -> bytes:
        """The whole blob; FileNotFoundError when absent."""

    def iter_range(self, job_id: str, name: str, start: int, end: int) -> Iterator[bytes]:
        """Bytes ``start`` to ``end`` inclusive, in chunks."""

    def names(self, job_id: str) -> list[str]:
        """Names of the job's complete blobs, sorted."""

    def discard_partial(self, job_id: str) -> None:
        """Remove temp files a crashed writer left behind."""

    def delete(self, job_id: str) -> None:
        """Remove every blob of the job (no error when absent)."""

    def jobs_before(self, cutoff: float) -> list[str]:
        """Ids of jobs whose blobs were last written before ``cutoff`` (epoch seconds)."""

    def ping(self) -> None:
        """Raise when the storage is not writable (a full disk included)."""


class LocalStorage:
    """:class:`Storage` on a local (or shared-volume) directory."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _dir(self, job_id: str) -> Path:
        return self.root / check_job_id(job_id)

    def _path(self, job_id: str, name: str) -> Path:
        return self._dir(job_id) / check_name(name)

    def put(self, job_id: str, name: str, data: bytes) -> None:
        try:
            write_atomic(self._path(job_id, name), data)
        except BaseException:
            self._drop_if_empty(job_id)
            raise

    def put_file(self, job_id: str, name: str, fileobj: BinaryIO) -> int:
        try:
            return write_stream_atomic(self._path(job_id, name), fileobj)
        except BaseException:
            self._drop_if_empty(job_id)
            raise

    def _drop_if_empty(self, job_id: str) -> None:
        """After a failed write: leave no empty job directory behind (rmdir of a directory
        with files in it fails, and is ignored)."""
        with contextlib.suppress(OSError):
            self._dir(job_id).rmdir()

    def get(self, job_id: str, name: str) -> bytes:
        return self._path(job_id, name).read_bytes()

    def iter_range(self, job_id: str, name: str, start: int, end: int) -> Iterator[bytes]:
        with self._path(job_id, name).open("rb") as fh:
            fh.seek(start)
            left = end - start + 1
            while left > 0:
                chunk = fh.read(min(READ_CHUNK_BYTES, left))
                if not chunk:
                    return
                left -= len(chunk)
                yield chunk

    def names(self, job_id: str) -> list[str]:
        d = self._dir(job_id)
        if not d.is_dir():
            return []
        return sorted(p.name for p in d.iterdir() if not p.name.startswith(TEMP_PREFIX))

    def discard_partial(self, job_id: str) -> None:
        d = self._dir(job_id)
        if d.is_dir():
            for p in d.glob(TEMP_PREFIX + "*"):
                p.unlink(missing_ok=True)

    def delete(self, job_id: str) -> None:
        shutil.rmtree(self._dir(job_id), ignore_errors=True)

    def jobs_before(self, cutoff: float) -> list[str]:
        out = []
        for d in self.root.iterdir():
            try:
                if d.name.isalnum() and d.is_dir() and d.stat().st_mtime < cutoff:
                    out.append(d.name)
            except FileNotFoundError:  # deleted while listing
                continue
        return sorted(out)

    def ping(self) -> None:
        """Write (and fsync) a small file, so a full disk fails the probe."""
        fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX, dir=self.root)
        try:
            os.write(fd, bytes(PING_BYTES))
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(tmp)


def open_storage(settings: Settings) -> Storage:
    """The storage the settings select: the S3 bucket of ``artifact_store``, else a local
    directory under data_dir."""
    if settings.artifact_store:
        from autoragdoll.service.s3storage import S3Storage

        return S3Storage.from_settings(settings)
    return LocalStorage(settings.storage_dir)
