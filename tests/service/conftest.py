"""Fixtures of the service tests: an in-process API (embedded store, no worker) and a
session-wide real deployment (Redis, Celery worker and uvicorn subprocesses)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared harness module

from s3_stack import s3_session  # noqa: E402
from service_stack import (  # noqa: E402
    ApiServer,
    Deployment,
    Worker,
    delete_prefix,
    redis_session,
    settings_kwargs,
)

from autoragdoll.service.app import create_app  # noqa: E402
from autoragdoll.service.settings import Settings  # noqa: E402


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The test Redis (shared server DB 11, or a private server when absent)."""
    yield from redis_session(tmp_path_factory.mktemp("redis-fallback"))


@pytest.fixture()
def api_settings(tmp_path: Path) -> Settings:
    """Embedded-mode settings in a temp dir (no worker consumes its queue)."""
    return Settings(**settings_kwargs(tmp_path / "data", None, max_upload_bytes=2_000_000,
                                      cors_origins=["https://dash.example"]))


@pytest.fixture()
def api(api_settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(api_settings)) as client:
        yield client


@pytest.fixture(scope="session")
def deployment(tmp_path_factory: pytest.TempPathFactory, redis_url: str) -> Iterator[Deployment]:
    """Real Redis + `celery worker` + uvicorn, shared by the end-to-end service tests."""
    root = tmp_path_factory.mktemp("deployment")
    kwargs = settings_kwargs(root / "data", redis_url, max_upload_bytes=8_000_000)
    worker = Worker(kwargs, root / "worker.log").launch()  # starts while the API does
    api = ApiServer(kwargs, root / "api.log").start()
    worker.wait_ready()
    dep = Deployment(kwargs, api, worker)
    try:
        yield dep
    finally:
        dep.http.close()
        api.stop(graceful=False)
        worker.stop(graceful=False)
        delete_prefix(redis_url, kwargs["key_prefix"])


@pytest.fixture(scope="session")
def s3_endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real S3 store: CI's SeaweedFS, else a private ``weed server -s3`` for the session."""
    yield from s3_session(tmp_path_factory.mktemp("seaweedfs"))
