"""The worker under failure, on a real Celery prefork worker and real Redis: SIGKILL mid-job,
a job that kills every worker, cancel while queued or running, Redis restarting with AOF,
reruns of finished jobs, and retention."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

from service_stack import (
    FINAL,
    RedisServer,
    Stack,
    direct_artifacts,
    pool_pid,
    record,
    sample_bytes,
    submit,
    wait_for,
    wait_status,
)

from autoragdoll.service.jobstore import JobRecord, new_job_id
from autoragdoll.service.problems import problem_type
from autoragdoll.service.queue import JobQueue

ARTIFACTS = ["diagnostics.json", "preview.glb", "ragdoll.json", "ragdoll.xml", "rigged.glb", "skeleton.json",
             "timings.json"]
MESH = sample_bytes("humanoid", segments=8)
STAGE_DELAY_S = 0.2  # a kill at stage >= 1 or 3 still has seconds of pipeline left to hit
ORPHAN_GRACE_S = 1.0


def wait_running(stack: Stack, job_id: str, *, attempt: int, min_stage: int = 1) -> JobRecord:
    """The record once attempt ``attempt`` has started stage ``min_stage`` or later."""
    return wait_for(lambda: (j := record(stack, job_id)).status == "running"
                    and j.attempts == attempt and j.stage_index >= min_stage and j,
                    60, what=f"attempt {attempt} of {job_id} running")


def assert_one_clean_artifact_set(stack: Stack, job_id: str) -> None:
    """Exactly the input plus one of each artifact, no temp files, bytes as a direct run."""
    assert stack.storage.names(job_id) == sorted(["input.obj", *ARTIFACTS])
    job_dir = stack.settings.storage_dir / job_id
    assert sorted(p.name for p in job_dir.iterdir()) == sorted(["input.obj", *ARTIFACTS])
    direct = direct_artifacts(MESH, "obj")
    for name in ARTIFACTS:
        if name != "timings.json":
            assert stack.storage.get(job_id, name) == direct[name], name


def test_sigkill_mid_job_retries_and_leaves_one_artifact_set(make_stack: Any) -> None:
    stack = make_stack(test_stage_delay_s=STAGE_DELAY_S, max_attempts=3)
    job_id = submit(stack.http, MESH).json()["id"]
    first = wait_running(stack, job_id, attempt=1, min_stage=3)
    os.kill(pool_pid(first), signal.SIGKILL)
    job = wait_status(stack.http, job_id, FINAL, timeout=90)
    assert job["status"] == "succeeded", job
    assert job["attempts"] == 2
    assert pool_pid(record(stack, job_id)) != pool_pid(first)
    assert_one_clean_artifact_set(stack, job_id)


def test_job_that_kills_every_worker_ends_failed(make_stack: Any) -> None:
    stack = make_stack(test_stage_delay_s=STAGE_DELAY_S, max_attempts=2)
    job_id = submit(stack.http, MESH).json()["id"]
    for attempt in (1, 2):
        os.kill(pool_pid(wait_running(stack, job_id, attempt=attempt)), signal.SIGKILL)
    job = wait_status(stack.http, job_id, FINAL, timeout=60)
    assert job["status"] == "failed" and job["attempts"] == 2
    assert job["error"]["type"] == problem_type("worker-lost")
    assert stack.storage.names(job_id) == ["input.obj"]
    # the worker survived it and still serves other jobs
    other = submit(stack.http, MESH).json()["id"]
    assert wait_status(stack.http, other, FINAL, timeout=90)["status"] == "succeeded"


def test_canceled_queued_job_never_runs(make_stack: Any) -> None:
    stack = make_stack(test_stage_delay_s=0.2)
    busy, victim, after = (submit(stack.http, MESH).json()["id"] for _ in range(3))
    wait_running(stack, busy, attempt=1)
    r = stack.http.delete(f"/v1/jobs/{victim}")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    assert wait_status(stack.http, after, FINAL, timeout=90)["status"] == "succeeded"
    job = record(stack, victim)  # its message was delivered before `after` (FIFO) and ignored
    assert job.status == "canceled" and job.attempts == 0 and job.started_at is None
    assert stack.storage.names(victim) == ["input.obj"]


def test_canceled_running_job_stops_at_next_stage_boundary(make_stack: Any) -> None:
    stack = make_stack(test_stage_delay_s=0.5)
    job_id = submit(stack.http, MESH).json()["id"]
    at_cancel = wait_running(stack, job_id, attempt=1, min_stage=2)
    r = stack.http.delete(f"/v1/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    # the one pool process is free again only once the canceled run has stopped
    after = submit(stack.http, MESH).json()["id"]
    assert wait_status(stack.http, after, FINAL, timeout=90)["status"] == "succeeded"
    job = record(stack, job_id)
    assert job.status == "canceled" and job.attempts == 1
    assert job.stage_index <= at_cancel.stage_index + 1 < job.stage_total
    assert stack.storage.names(job_id) == ["input.obj"]
    assert stack.http.get(f"/v1/jobs/{job_id}/artifacts/rigged.glb").status_code == 409


def test_redis_restart_with_aof_loses_no_accepted_job(make_stack: Any, tmp_path: Path) -> None:
    server = RedisServer(tmp_path / "own-redis", appendonly=True)
    server.start()
    try:
        stack = make_stack(url=server.url, test_stage_delay_s=0.1, soft_time_limit_s=20,
                           hard_time_limit_s=25, visibility_timeout_s=30)
        ids = [submit(stack.http, MESH).json()["id"] for _ in range(4)]
        wait_running(stack, ids[0], attempt=1)
        server.stop(signal.SIGKILL)  # a crash: only the AOF (fsync always) survives
        time.sleep(1.0)
        server.start()
        jobs = [wait_status(stack.http, i, FINAL, timeout=120) for i in ids]
        assert [j["status"] for j in jobs] == ["succeeded"] * 4, jobs
        for job_id in ids:
            assert stack.storage.names(job_id) == sorted(["input.obj", *ARTIFACTS])
    finally:
        server.stop()


def test_rerun_of_finished_job_is_harmless_and_expired_jobs_are_swept(make_stack: Any) -> None:
    stack = make_stack(retention_s=5.0, sweep_interval_s=0.25, orphan_grace_s=ORPHAN_GRACE_S)
    orphan = new_job_id()  # an input whose record was never written
    stack.storage.put(orphan, "input.obj", MESH)
    aged = time.time() - 2 * ORPHAN_GRACE_S
    os.utime(stack.settings.storage_dir / orphan, (aged, aged))
    wait_for(lambda: not stack.storage.names(orphan), 10, what="orphan sweep")
    job_id = submit(stack.http, MESH).json()["id"]
    done = wait_status(stack.http, job_id, FINAL, timeout=90)
    assert done["status"] == "succeeded"
    before = {n: stack.storage.get(job_id, n) for n in stack.storage.names(job_id)}
    time.sleep(ORPHAN_GRACE_S)  # the job's files outlive the grace period: its record owns them
    assert stack.storage.names(job_id) == sorted(before)
    JobQueue(stack.settings).enqueue(job_id)  # a duplicate delivery of a finished job
    # a job queued behind the duplicate finishes only after the one pool process handled it
    behind = submit(stack.http, MESH).json()["id"]
    assert wait_status(stack.http, behind, FINAL, timeout=90)["status"] == "succeeded"
    assert stack.http.get(f"/v1/jobs/{job_id}").json() == done
    assert {n: stack.storage.get(job_id, n) for n in stack.storage.names(job_id)} == before
    wait_for(lambda: stack.http.get(f"/v1/jobs/{job_id}").status_code == 404, 15,
             what="retention expiry")
    wait_for(lambda: stack.store.get(job_id) is None and not stack.storage.names(job_id), 10,
             what="sweep to delete record and files")
    listed = stack.http.get("/v1/jobs").json()["items"]
    assert job_id not in [j["id"] for j in listed]
    assert json.loads(before["timings.json"])["total"] > 0
