"""Time limits on a real Celery prefork worker: a pipeline run past the soft limit ends the
job ``failed`` with type ``time-limit`` after one attempt, and the worker keeps serving;
a delivery killed by the hard limit (or ending in an error outside the pipeline) fails
its job instead of leaving it ``running``."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from celery.exceptions import TimeLimitExceeded
from service_stack import (
    FINAL,
    SLOWER_SEGMENTS,
    pool_pid,
    record,
    sample_bytes,
    slow_mesh,
    submit,
    wait_for,
    wait_status,
)

from autoragdoll.service.jobstore import (
    FAILED,
    QUEUED,
    RUNNING,
    SUCCEEDED,
    JobRecord,
    SqliteJobStore,
    new_job_id,
)
from autoragdoll.service.problems import problem_type
from autoragdoll.service.settings import Settings
from autoragdoll.worker.runner import fail_unfinished

# The small job run after the slow one, in a fresh pool process after a kill, must finish
# within the soft limit on a busy 2-core machine (it takes ~2.5 s at a load of 11).
SOFT_LIMIT_S = 4.0
HARD_LIMIT_S = 10.0
SMALL_MESH = sample_bytes("humanoid", segments=8)
NO_REDELIVERY_WAIT_S = 1.5
# The limits count from the task's start; started_at is stamped a little later, at the claim.
CLAIM_SLACK_S = 0.2
# Time the worker's main process takes to kill a pool process past the hard limit and record.
KILL_SLACK_S = 3.0


@pytest.mark.parametrize("frozen", [False, True], ids=["soft-limit-handled", "hard-limit-kills"])
def test_time_limit_fails_the_job_once_and_the_worker_keeps_serving(
        make_stack: Any, frozen: bool) -> None:
    """Past the soft limit the runner records the failure and its pool process serves on;
    a pool process that cannot (stopped by SIGSTOP, as if stuck in C code) is killed at the
    hard limit and the worker's main process records the failure (JobTask.on_failure)."""
    stack = make_stack(soft_time_limit_s=SOFT_LIMIT_S, hard_time_limit_s=HARD_LIMIT_S,
                       max_attempts=3)
    # rigged as it is, not on a proxy: seconds past the soft limit on any machine
    r = submit(stack.http, slow_mesh(SLOWER_SEGMENTS), "slow.obj", options={"work_vertices": 0})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    if frozen:
        running = wait_for(lambda: (j := record(stack, job_id)).status == RUNNING
                           and j.stage is not None and j, 30, interval=0.01,
                           what="the slow job to start its first stage")
        os.kill(pool_pid(running), signal.SIGSTOP)
    job = wait_status(stack.http, job_id, FINAL, timeout=60)
    assert job["status"] == "failed", job
    assert job["error"]["type"] == problem_type("time-limit") and job["error"]["status"] == 422
    assert job["error"]["stage"] not in (None, "unknown", "export")  # stopped mid-pipeline
    assert job["attempts"] == 1 and job["artifacts"] == []
    rec = record(stack, job_id)
    assert rec.started_at is not None and rec.finished_at is not None
    ran = rec.finished_at - rec.started_at
    if frozen:  # recorded by the main process once the hard limit killed the pool process
        assert HARD_LIMIT_S - CLAIM_SLACK_S <= ran < HARD_LIMIT_S + KILL_SLACK_S, ran
    else:  # recorded by the runner at the soft limit
        assert SOFT_LIMIT_S - CLAIM_SLACK_S <= ran < HARD_LIMIT_S, ran
    # (no physics preview: the small job must fit in the soft limit on a busy machine)
    after = submit(stack.http, SMALL_MESH, options={"physics_preview": False}).json()["id"]
    done = wait_status(stack.http, after, FINAL, timeout=60)
    assert done["status"] == "succeeded" and done["attempts"] == 1, done
    # the one pool process served on, or (killed) was replaced
    assert (pool_pid(record(stack, after)) == pool_pid(rec)) is not frozen
    time.sleep(NO_REDELIVERY_WAIT_S)
    again = record(stack, job_id)
    assert again.status == FAILED and again.attempts == 1  # acknowledged, never redelivered
    assert stack.storage.names(job_id) == ["input.obj"]


@pytest.fixture()
def store(tmp_path: Path) -> SqliteJobStore:
    return SqliteJobStore(tmp_path / "jobs.sqlite")


def _running(store: SqliteJobStore, stage: str = "decomposition") -> JobRecord:
    now = time.time()
    job = JobRecord(id=new_job_id(now), status=QUEUED, filename="a.obj", file_type="obj",
                    size=1, options={}, created_at=now)
    store.create(job)
    claimed = store.update(job.id, expect={QUEUED}, new_attempt=True, changes={
        "status": RUNNING, "token": "attempt1", "started_at": now, "stage": stage})
    assert claimed is not None
    return claimed


def test_hard_time_limit_fails_the_running_job(store: SqliteJobStore, tmp_path: Path) -> None:
    """What the worker's main process does when the hard limit killed the pool process."""
    settings = Settings(data_dir=tmp_path, soft_time_limit_s=SOFT_LIMIT_S,
                        hard_time_limit_s=HARD_LIMIT_S)
    job = _running(store)
    assert fail_unfinished(job.id, TimeLimitExceeded(HARD_LIMIT_S), store=store,
                           settings=settings) == "time-limit"
    failed = store.get(job.id)
    assert failed is not None and failed.status == FAILED and failed.attempts == 1
    assert failed.error is not None and failed.error["type"] == problem_type("time-limit")
    assert failed.error["stage"] == "decomposition"
    assert failed.expires_at is not None and failed.expires_at > time.time()
    assert fail_unfinished(job.id, TimeLimitExceeded(1), store=store,
                           settings=settings) == "left-alone"
    assert store.get(job.id) == failed


def test_error_outside_the_pipeline_fails_the_job_but_spares_finished_ones(
        store: SqliteJobStore, tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    job = _running(store, stage="export")
    assert fail_unfinished(job.id, OSError("disk full"), store=store,
                           settings=settings) == "failed"
    failed = store.get(job.id)
    assert failed is not None and failed.error is not None
    assert failed.error["type"] == problem_type("internal-error")
    assert "disk full" not in failed.error["detail"] and job.id in failed.error["detail"]
    done = _running(store)
    store.update(done.id, expect={RUNNING}, changes={"status": SUCCEEDED})
    assert fail_unfinished(done.id, OSError("late"), store=store,
                           settings=settings) == "left-alone"
    assert store.get(done.id).status == SUCCEEDED  # type: ignore[union-attr]
    assert fail_unfinished(new_job_id(), OSError("x"), store=store,
                           settings=settings) == "left-alone"


@pytest.mark.parametrize("redis_url", [None, "redis://127.0.0.1:6379/0"])
def test_celery_config_follows_the_settings(tmp_path: Path, redis_url: str | None,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AUTORAGDOLL_DATA_DIR", str(tmp_path))  # where importing the app writes
    from autoragdoll.service.queue import TASK_RUN_JOB, celery_config
    from autoragdoll.worker.tasks import run_job

    settings = Settings(data_dir=tmp_path, redis_url=redis_url, soft_time_limit_s=7,
                        hard_time_limit_s=9, visibility_timeout_s=11, max_tasks_per_child=5)
    conf = celery_config(settings)
    assert conf["task_serializer"] == conf["result_serializer"] == "json"
    assert conf["accept_content"] == ["json"]
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1 and conf["worker_max_tasks_per_child"] == 5
    assert (conf["task_soft_time_limit"], conf["task_time_limit"]) == (7, 9)
    if redis_url:
        assert conf["broker_transport_options"]["visibility_timeout"] == 11
    assert run_job.name == TASK_RUN_JOB and run_job.acks_late and run_job.reject_on_worker_lost
    with pytest.raises(ValueError, match="soft_time_limit_s < hard_time_limit_s"):
        Settings(data_dir=tmp_path, soft_time_limit_s=9, hard_time_limit_s=9)
