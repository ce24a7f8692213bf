"""The producer's publish: a channel that broke under a publish (kombu raises a plain
AttributeError on the SQLite transport) gets one more try on a new connection; a broker
that is down is reported at once, after kombu's own retries."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from kombu.exceptions import OperationalError

from autoragdoll.service.queue import TASK_RUN_JOB, JobQueue
from autoragdoll.service.settings import Settings
from tests.service.service_stack import settings_kwargs


def _queue(tmp_path: Path) -> JobQueue:
    return JobQueue(Settings(**settings_kwargs(tmp_path / "data", None)))


def _messages(tmp_path: Path) -> list[dict[str, Any]]:
    """Task names and args of the messages waiting in the embedded broker."""
    import sqlite3

    with sqlite3.connect(tmp_path / "data" / "broker.sqlite") as db:
        rows = db.execute("SELECT payload FROM kombu_message").fetchall()
    out = []
    for (payload,) in rows:
        msg = json.loads(payload)
        out.append({"task": msg["headers"]["task"], "args": msg["headers"]["argsrepr"]})
    return out


def test_a_broken_channel_gets_one_retry_on_a_new_connection(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    queue = _queue(tmp_path)
    real = queue._app.send_task
    calls: list[dict[str, Any]] = []

    def flaky(*args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs)
        if len(calls) == 1:
            raise AttributeError("'NoneType' object has no attribute 'client'")
        return real(*args, **kwargs)

    monkeypatch.setattr(queue._app, "send_task", flaky)
    queue.enqueue("job-1")
    assert len(calls) == 2 and calls[1].get("connection") is not None
    assert _messages(tmp_path) == [{"task": TASK_RUN_JOB, "args": "['job-1']"}]


def test_an_unreachable_broker_is_raised_without_a_second_try(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    queue = _queue(tmp_path)
    calls: list[int] = []

    def down(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        raise OperationalError("broker unreachable")

    monkeypatch.setattr(queue._app, "send_task", down)
    with pytest.raises(OperationalError):
        queue.enqueue("job-2")
    assert calls == [1]


def test_a_failure_of_the_retry_is_raised(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    queue = _queue(tmp_path)

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise AttributeError("still broken")

    monkeypatch.setattr(queue._app, "send_task", broken)
    with pytest.raises(AttributeError, match="still broken"):
        queue.enqueue_webhook("job-3")
