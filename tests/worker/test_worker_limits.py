"""Resource limits and cancel on a real Celery prefork worker: a job past the memory or
CPU-time cap ends ``failed`` with a typed ``resource-limit`` problem naming the limit and
the worker runs the next job; DELETE of a running job kills its computation and frees the
worker within 2 s; progress and the claim's lease are recorded while a job runs."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest
from service_stack import (
    FINAL,
    pool_pid,
    record,
    sample_bytes,
    slow_mesh,
    submit,
    wait_for,
    wait_status,
)

from autoragdoll.service.api.schemas import job_public
from autoragdoll.service.jobstore import QUEUED, RUNNING, JobRecord, SqliteJobStore, new_job_id
from autoragdoll.service.problems import problem_type
from autoragdoll.service.settings import Settings
from autoragdoll.worker.runner import ClaimMonitor
from autoragdoll.worker.sandbox import Progress

SMALL_MESH = sample_bytes("humanoid", segments=8)
# A small job's pipeline process peaks near 0.75 GB of address space; the slow mesh's peaked
# well over 1.5 GB until its skinning moved to the iterative solve, and now passes 1.1 GB but
# not always 1.2 GB. Its CPU time is about 0.5 s against many seconds.
MEMORY_LIMIT_MB = 950
CPU_LIMIT_S = 1.2
FREED_WITHIN_S = 2.0


def children(pid: int) -> set[int]:
    """Child processes of ``pid`` (empty once it is gone)."""
    out: set[int] = set()
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as fh:
                out.update(int(p) for p in fh.read().split())
    except FileNotFoundError:
        pass
    return out


@pytest.mark.parametrize(("limit", "settings"), [
    ("memory", {"memory_limit_mb": MEMORY_LIMIT_MB}),
    ("cpu_time", {"cpu_limit_s": CPU_LIMIT_S}),
])
def test_a_job_past_a_resource_limit_fails_typed_and_the_worker_keeps_serving(
        make_stack: Any, limit: str, settings: dict[str, Any]) -> None:
    stack = make_stack(**settings)
    big = submit(stack.http, slow_mesh(), "big.obj").json()["id"]
    small = submit(stack.http, SMALL_MESH).json()["id"]
    job = wait_status(stack.http, big, FINAL, timeout=120)
    assert job["status"] == "failed", job
    error = job["error"]
    assert error["type"] == problem_type("resource-limit") and error["limit"] == limit, error
    assert error["status"] == 422 and error["stage"] not in (None, "unknown")
    assert job["attempts"] == 1 and stack.storage.names(big) == ["input.obj"]
    resources = record(stack, big).timings["resources"]  # type: ignore[index]
    if limit == "memory":
        assert resources["peak_rss_bytes"] < MEMORY_LIMIT_MB * 1024 * 1024
    else:
        assert resources["cpu_s"] >= 0.9 * CPU_LIMIT_S
    done = wait_status(stack.http, small, FINAL, timeout=120)
    assert done["status"] == "succeeded", done  # same worker, next job
    artifact = stack.http.get(f"/v1/jobs/{big}/artifacts/rigged.glb")
    assert artifact.status_code == 409 and artifact.json()["error"]["type"] == error["type"]
    assert stack.worker.proc is not None and stack.worker.proc.poll() is None


def test_progress_moves_within_a_stage_and_cancel_kills_the_run_and_frees_the_worker(
        make_stack: Any) -> None:
    """A big mesh's long stages report fractions that a polling client sees (never going
    back); DELETE then kills the computation and the worker takes the next job within 2 s."""
    stack = make_stack(cancel_poll_s=0.1)
    slow = submit(stack.http, slow_mesh(), "slow.obj").json()["id"]
    after = submit(stack.http, SMALL_MESH).json()["id"]
    seen: list[float] = []

    def mid_stage() -> bool:
        job = stack.http.get(f"/v1/jobs/{slow}").json()
        assert job["status"] in ("queued", "running"), job
        if job["status"] == "running" and job["stage"]:
            seen.append(job["progress"])
            total = record(stack, slow).stage_total
            return 1e-6 < (job["progress"] * total) % 1.0 < 1 - 1e-6
        return False

    wait_for(mid_stage, 120, interval=0.02, what="fractional progress of the slow job")
    assert seen == sorted(seen), seen
    running = record(stack, slow)
    pool = pool_pid(running)
    (pipeline_pid,) = wait_for(lambda: children(pool), 10, what="the pipeline process")
    start = time.monotonic()
    r = stack.http.delete(f"/v1/jobs/{slow}")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    wait_for(lambda: pipeline_pid not in children(pool), FREED_WITHIN_S,
             what="the pipeline process to be killed")
    wait_for(lambda: record(stack, after).status != QUEUED, FREED_WITHIN_S,
             what="the worker to take the next job")
    assert time.monotonic() - start < FREED_WITHIN_S
    assert wait_status(stack.http, after, FINAL, timeout=120)["status"] == "succeeded"
    job = record(stack, slow)
    assert job.status == "canceled" and job.attempts == 1 and job.artifacts is None
    assert stack.storage.names(slow) == ["input.obj"]


@pytest.fixture()
def running_job(tmp_path: Path) -> tuple[SqliteJobStore, JobRecord, Settings]:
    settings = Settings(data_dir=tmp_path, lease_s=3.0)
    store = SqliteJobStore(settings.jobs_db)
    now = time.time()
    job = JobRecord(id=new_job_id(now), status=QUEUED, filename="a.obj", file_type="obj",
                    size=1, options={}, created_at=now)
    store.create(job)
    claimed = store.update(job.id, expect={QUEUED}, new_attempt=True, changes={
        "status": RUNNING, "token": "t1", "started_at": now, "lease_until": now + 3.0})
    assert claimed is not None
    return store, claimed, settings


def test_fractional_progress_and_lease_reach_the_record(
        running_job: tuple[SqliteJobStore, JobRecord, Settings]) -> None:
    store, job, settings = running_job
    monitor = ClaimMonitor(job.id, "t1", store, settings)
    monitor.progress(Progress("skinning", 8, 11, 0.0))
    monitor.last_write = 0.0  # as if the write interval had passed
    before = time.time()
    monitor.progress(Progress("skinning", 8, 11, 0.5))
    rec = store.get(job.id)
    assert rec is not None and rec.stage == "skinning" and rec.stage_fraction == 0.5
    assert job_public(rec).progress == pytest.approx(8.5 / 11)
    assert rec.lease_until is not None and rec.lease_until >= before + settings.lease_s
    monitor.progress(Progress("skinning", 8, 11, 0.6))  # within the write interval: skipped
    assert store.get(job.id).stage_fraction == 0.5  # type: ignore[union-attr]


def test_a_stages_first_fraction_is_recorded_at_once(
        running_job: tuple[SqliteJobStore, JobRecord, Settings]) -> None:
    """A stage whose fractions all come within the write interval still shows that it
    moves: its first fraction is written at once, the next ones wait for the interval."""
    store, job, settings = running_job
    monitor = ClaimMonitor(job.id, "t1", store, settings)
    monitor.progress(Progress("skinning", 8, 11, 0.0))
    monitor.progress(Progress("skinning", 8, 11, 0.15))  # at once, though just written
    assert store.get(job.id).stage_fraction == 0.15  # type: ignore[union-attr]
    monitor.progress(Progress("skinning", 8, 11, 0.45))  # within the interval: skipped
    assert store.get(job.id).stage_fraction == 0.15  # type: ignore[union-attr]
    monitor.progress(Progress("ragdoll", 9, 11, 0.0))
    monitor.progress(Progress("ragdoll", 9, 11, 0.5))  # a new stage's first fraction
    rec = store.get(job.id)
    assert rec is not None and rec.stage == "ragdoll" and rec.stage_fraction == 0.5


def test_the_monitor_stops_a_canceled_or_superseded_run(
        running_job: tuple[SqliteJobStore, JobRecord, Settings]) -> None:
    from autoragdoll.pipeline.errors import Canceled
    from autoragdoll.worker.runner import Superseded

    store, job, settings = running_job
    monitor = ClaimMonitor(job.id, "t1", store, settings)
    monitor.watch()  # still ours: nothing happens
    store.update(job.id, expect={RUNNING}, changes={"token": "t2"})
    with pytest.raises(Superseded):
        monitor.watch()
    store.update(job.id, expect={RUNNING}, changes={"status": "canceled"})
    with pytest.raises(Canceled):
        ClaimMonitor(job.id, "t2", store, settings).watch()


def test_hostile_files_past_the_upload_end_typed_and_the_worker_survives(
        make_stack: Any) -> None:
    """What the upload checks cannot see (coordinates, encodings, a big data: URI) the
    worker ends as typed failures or successes; its pool process and pipeline stay under
    the memory cap and the worker lives on."""
    from tests.pipeline.hostile_meshes import huge_data_uri_gltf, latin1_comment, obj_coordinates_1e150

    stack = make_stack(memory_limit_mb=3072)
    cases = {
        "coords.obj": (obj_coordinates_1e150(), {"invalid-geometry"}),
        "latin1.obj": (latin1_comment("obj"), None),
        "latin1.off": (latin1_comment("off"), None),
        "latin1.stl": (latin1_comment("stl"), None),
        "big-uri.gltf": (huge_data_uri_gltf(48), None),
    }
    ids = {}
    for name, (data, _) in cases.items():
        r = submit(stack.http, data, name)
        assert r.status_code == 202, (name, r.text)
        ids[name] = r.json()["id"]
    for name, (_, codes) in cases.items():
        job = wait_status(stack.http, ids[name], FINAL, timeout=120)
        if codes is None:  # decodable input: a rig, or a typed geometry verdict
            ok = job["status"] == "succeeded" or job["error"]["code"] not in (
                "internal-error", "pipeline-crashed", "resource-limit", "unreadable-mesh")
        else:
            ok = job["status"] == "failed" and job["error"]["code"] in codes
        assert ok, (name, job)
        resources = (record(stack, ids[name]).timings or {}).get("resources")
        assert resources and resources["peak_rss_bytes"] < 3072 * 1024 * 1024, (name, resources)
    assert stack.worker.proc is not None and stack.worker.proc.poll() is None
