"""Error paths over HTTP: typed pipeline errors of a run (MeshTooLarge, DegenerateSkeleton),
internal errors (generic detail, traceback in the log with the job id), the 500 handler, an
unreachable queue, artifacts of a failed job (409 with its error), and the JSON log lines."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_stack import sample_bytes, submit

from autoragdoll.pipeline import skeleton, skinning
from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.service import logs
from autoragdoll.service.app import create_app
from autoragdoll.service.jobstore import open_store
from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem_type
from autoragdoll.service.queue import JobQueue
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import open_storage
from autoragdoll.worker import runner

OBJ = sample_bytes("humanoid", segments=8)
SECRET = "s3cret-internal-path"


def _run(settings: Settings, job_id: str) -> str:
    """What a worker would do with the job, in-process."""
    return runner.run_job(job_id, store=open_store(settings), storage=open_storage(settings),
                          settings=settings)


def _failed_job(api: TestClient, settings: Settings, options: dict[str, Any] | None = None
                ) -> dict[str, Any]:
    job = submit(api, OBJ, options=options).json()
    assert _run(settings, job["id"]) == "failed"
    body = api.get(f"/v1/jobs/{job['id']}").json()
    assert body["status"] == "failed"
    return dict(body)


def _assert_artifact_is_409_with(api: TestClient, job: dict[str, Any], code: str) -> None:
    r = api.get(f"/v1/jobs/{job['id']}/artifacts/rigged.glb")
    assert r.status_code == 409 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    body = r.json()
    assert body["type"] == problem_type("job-failed") and body["status"] == 409
    assert body["error"] == job["error"] and body["error"]["type"] == problem_type(code)
    assert job["error"]["detail"] in body["detail"]


def test_mesh_too_large_fails_the_job_and_its_artifacts_answer_409(
        api: TestClient, api_settings: Settings) -> None:
    job = _failed_job(api, api_settings, {"max_vertices": 10})
    error = job["error"]
    assert error["type"] == problem_type("mesh-too-large") and error["status"] == 413
    assert error["stage"] == "mesh_loading" and "10" in error["detail"]
    _assert_artifact_is_409_with(api, job, "mesh-too-large")


def test_degenerate_skeleton_fails_the_job_with_its_stage(
        api: TestClient, api_settings: Settings, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_joints(*_: Any, **__: Any) -> None:
        raise DegenerateSkeleton("fewer than two joints were found", stage="skeleton")

    monkeypatch.setattr(skeleton, "run", no_joints)
    job = _failed_job(api, api_settings)
    error = job["error"]
    assert error["type"] == problem_type("degenerate-skeleton") and error["status"] == 422
    assert error["stage"] == "skeleton" and error["detail"] == "fewer than two joints were found"
    _assert_artifact_is_409_with(api, job, "degenerate-skeleton")


def test_internal_error_is_generic_to_the_client_and_logged_with_the_job_id(
        api: TestClient, api_settings: Settings, monkeypatch: pytest.MonkeyPatch,
        tmp_path: Path) -> None:
    def broken(*_: Any, **__: Any) -> None:
        raise RuntimeError(SECRET)

    monkeypatch.setattr(skinning, "run", broken)
    log_path = tmp_path / "worker.log"
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    with log_path.open("w") as stream:  # a real file: the pipeline's child process logs too
        logs.configure("INFO", "json", stream)
        try:
            job = _failed_job(api, api_settings)
        finally:
            root.handlers[:] = saved[0]
            root.setLevel(saved[1])
    error = job["error"]
    assert error["type"] == problem_type("internal-error") and error["stage"] == "skinning"
    assert SECRET not in json.dumps(job) and "RuntimeError" not in error["detail"]
    assert job["id"] in error["detail"]
    lines = [json.loads(line) for line in log_path.read_text().splitlines()]
    mine = [line for line in lines if line.get("job_id") == job["id"]]
    tracebacks = [line for line in mine if SECRET in line.get("traceback", "")]
    assert len(tracebacks) == 1 and tracebacks[0]["level"] == "ERROR"
    stages = {line["stage"]: line["duration_s"] for line in mine if "duration_s" in line}
    assert {"mesh_loading", "projection", "skeleton"} <= set(stages)  # the pipeline's stages
    assert all(d >= 0.0 for d in stages.values())
    _assert_artifact_is_409_with(api, job, "internal-error")


def test_unhandled_exception_is_a_generic_500_problem_with_a_logged_reference(
        api_settings: Settings, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    with TestClient(create_app(api_settings), raise_server_exceptions=False) as client:
        job = submit(client, OBJ).json()

        def boom(*_: Any, **__: Any) -> None:
            raise KeyError(SECRET)

        monkeypatch.setattr(client.app.state.store, "get", boom)  # type: ignore[attr-defined]
        with caplog.at_level(logging.ERROR):
            r = client.get(f"/v1/jobs/{job['id']}")
    assert r.status_code == 500 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    body = r.json()
    assert body["type"] == problem_type("internal-error") and body["status"] == 500
    assert SECRET not in r.text and "KeyError" not in r.text
    reference = body["reference"]
    assert reference in body["detail"]
    logged = [rec for rec in caplog.records if getattr(rec, "reference", None) == reference]
    assert len(logged) == 1 and logged[0].exc_info and SECRET in str(logged[0].exc_info[1])


def test_unreachable_queue_is_503_and_the_job_is_failed(
        api: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    def down(self: JobQueue, job_id: str) -> None:
        raise ConnectionRefusedError(SECRET)

    monkeypatch.setattr(JobQueue, "enqueue", down)
    r = submit(api, OBJ)
    assert r.status_code == 503 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert r.json()["type"] == problem_type("queue-unavailable") and int(r.headers["retry-after"]) >= 1
    assert SECRET not in r.text
    jobs = api.get("/v1/jobs").json()["items"]
    assert len(jobs) == 1 and jobs[0]["status"] == "failed"
    assert jobs[0]["error"]["type"] == problem_type("queue-unavailable")
    assert SECRET not in json.dumps(jobs[0])


@pytest.fixture()
def json_log() -> Iterator[io.StringIO]:
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    stream = io.StringIO()
    logs.configure("INFO", "json", stream)
    try:
        yield stream
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])


def test_log_lines_are_json_with_job_id_stage_and_duration(json_log: io.StringIO) -> None:
    from autoragdoll.pipeline.timing import StageTimer

    timer = StageTimer()
    with logs.job_context("abc123"):
        with timer.stage("projection"):
            pass
        try:
            raise ValueError("bad")
        except ValueError:
            logging.getLogger("autoragdoll.test").exception("it broke")
    logging.getLogger("autoragdoll.test").warning("outside")
    logging.getLogger("autoragdoll.audit").info(json.dumps({"audit": "job.state", "to": "running"}))
    lines = [json.loads(line) for line in json_log.getvalue().splitlines()]
    assert [line.get("message") for line in lines][1:] == ["it broke", "outside", None]
    stage, broke, outside, audit = lines
    assert audit["audit"] == "job.state" and audit["to"] == "running" and audit["level"] == "INFO"
    assert stage["job_id"] == "abc123" and stage["stage"] == "projection"
    assert stage["duration_s"] == pytest.approx(timer.stages["projection"], abs=1e-6)
    assert stage["level"] == "INFO" and stage["logger"] == "autoragdoll.pipeline"
    assert broke["job_id"] == "abc123" and "ValueError: bad" in broke["traceback"]
    assert "job_id" not in outside and outside["level"] == "WARNING"
