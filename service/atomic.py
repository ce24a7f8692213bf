"""The one atomic file writer: a temp file in the target's directory, fsynced, renamed over it."""

from __future__ import annotations

import io
import os
import shutil
import tempfile
from pathlib import Path
from typing import BinaryIO

TEMP_PREFIX = ".tmp-"
COPY_CHUNK_BYTES = 256 * 1024


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one.

    The temp file (``.tmp-*`` beside the target) is removed if anything fails; the rename
    is made durable by an fsync of the directory. Parent directories are created.
    """
    write_stream_atomic(path, io.BytesIO(data))


def write_stream_atomic(path: Path, fileobj: BinaryIO) -> int:
    """:func:`write_atomic` of what ``fileobj`` holds from its position (copied in chunks);
    returns the bytes written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            shutil.copyfileobj(fileobj, fh, COPY_CHUNK_BYTES)
            size = fh.tell()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return size


def fsync_dir(path: Path) -> None:
    """Make a rename in directory ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
