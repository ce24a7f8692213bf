"""Fixtures of the worker tests: per-test deployments (in-process API, a real Celery worker
subprocess with test settings such as a per-stage delay) on the test Redis."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))  # shared harness

from s3_stack import s3_session  # noqa: E402
from service_stack import Stack, delete_prefix, redis_session, settings_kwargs  # noqa: E402


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The test Redis (shared server DB 11, or a private server when absent)."""
    yield from redis_session(tmp_path_factory.mktemp("redis-fallback"))


STACKS = pytest.StashKey[list[Stack]]()
LOG_TAIL_CHARS = 8000


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    """A failed test's report carries the tail of each of its workers' logs."""
    report = yield
    if report.failed and call.when == "call":
        for k, stack in enumerate(item.stash.get(STACKS, [])):
            report.sections.append((f"worker log of stack {k}", stack.worker.log()[-LOG_TAIL_CHARS:]))
    return report


@pytest.fixture()
def make_stack(request: pytest.FixtureRequest, tmp_path: Path,
               redis_url: str) -> Iterator[Callable[..., Stack]]:
    """Factory: ``make_stack(redis_url=None, start_worker=True, **settings)``."""
    stacks: list[Stack] = []
    request.node.stash[STACKS] = stacks

    def make(*, url: str | None = None, start_worker: bool = True, **overrides: Any) -> Stack:
        tmp = tmp_path / f"stack{len(stacks)}"
        kwargs = settings_kwargs(tmp / "data", url or redis_url, **overrides)
        stack = Stack(kwargs, tmp)
        stacks.append(stack)
        if start_worker:
            stack.worker.start()
        return stack

    yield make
    for stack in stacks:
        stack.close()
        if stack.settings.redis_url:
            try:
                delete_prefix(stack.settings.redis_url, stack.settings.key_prefix)
            except Exception:  # a private Redis already stopped by its test
                pass


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real S3 store: CI's SeaweedFS, else a private ``weed server -s3`` for the session."""
    yield from s3_session(tmp_path_factory.mktemp("seaweedfs"))
