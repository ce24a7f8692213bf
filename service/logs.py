"""Structured logs: one JSON object per line, with the job id, stage and duration when known.

:func:`configure` installs the handler on the root logger (``serve``, the API and the
Celery worker call it); :func:`job_context` tags every record logged while a job runs,
the pipeline's own stage records included, with that job's id. Imports neither FastAPI nor
Celery.
"""

from __future__ import annotations

import contextvars
import datetime as dt
import json
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Literal, TextIO

LogFormat = Literal["json", "text"]
TEXT_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"

_JOB_ID: contextvars.ContextVar[str | None] = contextvars.ContextVar("job_id", default=None)
# Attributes every LogRecord has; anything else on a record came from ``extra=``.
_STANDARD = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


@contextmanager
def job_context(job_id: str) -> Iterator[None]:
    """Tag the records logged inside the block (this thread or task) with ``job_id``."""
    token = _JOB_ID.set(job_id)
    try:
        yield
    finally:
        _JOB_ID.reset(token)


def current_job_id() -> str | None:
    """The job id of the current job context, if any."""
    return _JOB_ID.get()


class JobFilter(logging.Filter):
    """Stamps ``record.job_id`` from the current job context unless the caller set one."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "job_id", None) is None:
            record.job_id = _JOB_ID.get()
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time (UTC ISO 8601), level, logger, message, the job id,
    any ``extra=`` fields (stage, duration_s, ...), and the traceback of an exception. A
    message that is itself a JSON object contributes its keys instead of a message."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
        }
        message = record.getMessage()
        structured = _json_object(message)
        if structured is None:
            out["message"] = message
        else:  # a logger that writes JSON lines itself (the audit log): its keys, not a string
            out.update({k: v for k, v in structured.items() if k not in out})
        for key, value in vars(record).items():
            if key not in _STANDARD and value is not None:
                out[key] = value if _jsonable(value) else repr(value)
        if record.exc_info:
            out["traceback"] = self.formatException(record.exc_info)
        elif record.exc_text:
            out["traceback"] = record.exc_text
        return json.dumps(out, ensure_ascii=False)


def _json_object(text: str) -> dict[str, Any] | None:
    """``text`` parsed, when it is a JSON object; else None."""
    if not text.startswith("{"):
        return None
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True


def configure(level: str | int = "INFO", fmt: LogFormat = "json", stream: TextIO | None = None) -> None:
    """Send every log record to ``stream`` (stderr) as JSON lines (or plain text), once.

    Replaces the root logger's handlers, so calling it again only changes level and format.
    """
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    handler.addFilter(JobFilter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
