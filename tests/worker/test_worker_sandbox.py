"""The pipeline's child process (autoragdoll.worker.sandbox), run directly: the memory and
CPU caps end a run with a typed ``resource-limit`` record naming the limit, a crash in
native code is a typed ``pipeline-crashed`` record, a raising watcher kills the child at
once, fractional progress reaches the parent, and the calling process survives all of it
and runs the next job. The child is a fork of this process, so a monkeypatched
``run_pipeline`` stands in for a misbehaving pipeline."""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from service_stack import sample_bytes, wait_for
from threadpoolctl import threadpool_info

from autoragdoll.pipeline.errors import DegenerateMesh
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.service.problems import problem_type
from autoragdoll.service.settings import Settings
from autoragdoll.worker import sandbox
from autoragdoll.worker.runner import limits_of
from autoragdoll.worker.sandbox import ChildFailed, Limits, Progress, run_isolated

MESH = sample_bytes("humanoid", segments=8)
OPTIONS = PipelineOptions()
POLL_S = 0.05
MIB = 1024 * 1024


NO_LIMITS = Limits()


def run(limits: Limits = NO_LIMITS, **kwargs: Any) -> sandbox.ChildResult:
    progress: list[Progress] = kwargs.pop("progress", [])
    return run_isolated(kwargs.pop("data", MESH), "obj", OPTIONS, limits=limits,
                        on_progress=progress.append, watch=kwargs.pop("watch", lambda: None),
                        poll_s=POLL_S, **kwargs)


def vm_size() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


def child_pids() -> set[int]:
    """Live (non-zombie) children of this process."""
    out = set()
    for task in os.listdir(f"/proc/{os.getpid()}/task"):
        with open(f"/proc/{os.getpid()}/task/{task}/children") as fh:
            out.update(int(p) for p in fh.read().split())
    return out


def failure(**kwargs: Any) -> ChildFailed:
    before = child_pids()  # the session's own servers and workers
    with pytest.raises(ChildFailed) as info:
        run(**kwargs)
    assert child_pids() <= before  # reaped, whatever happened
    return info.value


def test_a_run_returns_the_artifacts_timings_and_usage() -> None:
    progress: list[Progress] = []
    result = run(progress=progress)
    assert {"rigged.glb", "ragdoll.json", "skeleton.json"} <= set(result.artifacts)
    assert result.artifacts["rigged.glb"][:4] == b"glTF"
    assert result.timings["total"] > 0 and result.usage.cpu_s > 0
    assert result.usage.peak_rss_bytes > 10 * MIB
    stages = [p.stage for p in progress]
    assert stages[0] == "mesh_loading" and stages[-1] == "export"
    assert [p.index for p in progress] == sorted(p.index for p in progress)


def test_memory_cap_ends_the_run_with_a_typed_error_and_the_caller_survives() -> None:
    cap = vm_size() + 200 * MIB  # the fork's own address space plus a little
    big = sample_bytes("humanoid", segments=160)  # ~194k vertices: far more than 200 MiB
    err = failure(limits=Limits(memory_bytes=cap), data=big)
    assert err.record["type"] == problem_type("resource-limit"), err.record
    assert err.record["limit"] == "memory" and "MiB" in err.record["detail"]
    assert err.record["stage"] not in (None, "unknown")
    assert err.usage.peak_rss_bytes < cap
    assert run().artifacts  # the same process runs the next job


def test_cpu_cap_ends_a_busy_run(monkeypatch: pytest.MonkeyPatch) -> None:
    def spin(*_: Any, progress: Any = None, **__: Any) -> None:
        progress("skinning", 8, 11)
        while True:
            pass

    monkeypatch.setattr(sandbox, "run_pipeline", spin)
    start = time.monotonic()
    err = failure(limits=Limits(cpu_s=1.0))
    assert err.record["type"] == problem_type("resource-limit")
    assert err.record["limit"] == "cpu_time" and err.record["stage"] == "skinning"
    assert err.usage.cpu_s >= sandbox.CPU_ACCOUNTING_SHARE and time.monotonic() - start < 30


def test_cpu_cap_also_stops_a_run_stuck_in_native_code(monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGXCPU cannot interrupt one long C call; the hard limit's SIGKILL does."""
    def native(*_: Any, **__: Any) -> None:
        signal.signal(signal.SIGXCPU, signal.SIG_IGN)  # as if the handler never got to run
        while True:
            pass

    monkeypatch.setattr(sandbox, "run_pipeline", native)
    err = failure(limits=Limits(cpu_s=1.0))
    assert err.record["limit"] == "cpu_time"


def test_allocation_failure_is_a_memory_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    def hog(*_: Any, progress: Any = None, **__: Any) -> None:
        progress("ragdoll", 9, 11)
        np.ones((1 << 40,), np.uint8)  # a terabyte

    monkeypatch.setattr(sandbox, "run_pipeline", hog)
    err = failure(limits=Limits(memory_bytes=vm_size() + 100 * MIB))
    assert err.record["limit"] == "memory" and err.record["stage"] == "ragdoll"


def _fill_to(share: float, cap: int) -> list[bytearray]:
    """Touch memory until this process's address space is ``share`` of ``cap``."""
    held = []
    while vm_size() < share * cap:
        held.append(bytearray(8 * MIB))
    return held


@pytest.mark.parametrize("busy", [False, True], ids=["deadlocked", "spinning"])
def test_a_run_hung_at_the_memory_cap_is_a_memory_limit(monkeypatch: pytest.MonkeyPatch,
                                                          busy: bool) -> None:
    """Native code whose allocation failed at the cap may hang instead of failing: near the
    cap, no CPU for STALL_S or no progress for NO_PROGRESS_NEAR_CAP_S ends the run."""
    cap = vm_size() + 200 * MIB

    def hung(*_: Any, progress: Any = None, **__: Any) -> None:
        progress("skinning", 8, 11)
        held = _fill_to(0.95, cap)
        while True:
            if not busy:
                time.sleep(3600)  # a deadlock: no CPU at all
        del held

    monkeypatch.setattr(sandbox, "NO_PROGRESS_NEAR_CAP_S", 3.0)  # the forked child's parent
    monkeypatch.setattr(sandbox, "run_pipeline", hung)
    started = time.monotonic()
    err = failure(limits=Limits(memory_bytes=cap))
    assert err.record["limit"] == "memory" and err.record["stage"] == "skinning"
    assert time.monotonic() - started < 20.0


def test_a_busy_run_near_the_cap_that_reports_progress_is_left_alone(
        monkeypatch: pytest.MonkeyPatch) -> None:
    cap = vm_size() + 200 * MIB

    def busy(*_: Any, progress: Any = None, **__: Any) -> Any:
        progress("skinning", 8, 11)
        held = _fill_to(0.95, cap)
        end = time.monotonic() + 4.0
        while time.monotonic() < end:  # CPU-bound and reporting, for longer than the limits
            progress("skinning", 8, 11, 0.5)
            sum(range(10_000))
        del held
        raise DegenerateMesh("finished the busy part")  # a typed end, not an allocation failure

    monkeypatch.setattr(sandbox, "NO_PROGRESS_NEAR_CAP_S", 1.0)
    monkeypatch.setattr(sandbox, "STALL_S", 1.0)
    monkeypatch.setattr(sandbox, "run_pipeline", busy)
    err = failure(limits=Limits(memory_bytes=cap))
    assert err.record["code"] == "degenerate-mesh" and err.record.get("limit") is None, err.record


@pytest.mark.parametrize("sig", [signal.SIGSEGV, signal.SIGABRT])
def test_a_crash_in_native_code_is_a_typed_failure(monkeypatch: pytest.MonkeyPatch,
                                                   sig: int) -> None:
    def crash(*_: Any, progress: Any = None, **__: Any) -> None:
        progress("refinement", 5, 11)
        faulthandler.disable()  # pytest's traceback dump is noise here
        os.kill(os.getpid(), sig)

    monkeypatch.setattr(sandbox, "run_pipeline", crash)
    err = failure()
    assert err.record["type"] == problem_type("pipeline-crashed")
    assert signal.Signals(sig).name in err.record["detail"]
    assert err.record["stage"] == "refinement"


def test_pipeline_errors_keep_their_type_and_stage() -> None:
    err = failure(data=b"v 0 0 0\nv 1 0 0\n")  # points, no faces
    assert err.record["code"] == "empty-mesh" and err.record["stage"] == "mesh_loading"


def test_a_raising_watcher_kills_the_child_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    def forever(*_: Any, progress: Any = None, **__: Any) -> None:
        progress("skinning", 8, 11)
        while True:
            time.sleep(0.01)

    class Stop(Exception):
        pass

    started = time.monotonic()

    def watch() -> None:
        if time.monotonic() - started > 0.3:
            raise Stop

    monkeypatch.setattr(sandbox, "run_pipeline", forever)
    before = child_pids()
    with pytest.raises(Stop):
        run(watch=watch)
    assert time.monotonic() - started < 0.3 + 5 * POLL_S + 0.5
    assert child_pids() <= before


def test_fractional_progress_reaches_the_parent(monkeypatch: pytest.MonkeyPatch) -> None:
    def stepping(*_: Any, progress: Any = None, **__: Any) -> Any:
        progress("skinning", 8, 11)
        for k in range(1, 5):
            time.sleep(sandbox.FRACTION_INTERVAL_S * 1.5)
            progress("skinning", 8, 11, k / 4)
        raise ValueError("stop here")

    monkeypatch.setattr(sandbox, "run_pipeline", stepping)
    progress: list[Progress] = []
    with pytest.raises(ChildFailed):
        run(progress=progress)
    assert [p.fraction for p in progress] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert {(p.stage, p.index, p.total) for p in progress} == {("skinning", 8, 11)}


def test_the_child_dies_with_its_parent() -> None:
    """A pool process killed mid-job takes its pipeline process with it."""
    read_fd, write_fd = os.pipe()
    middle = os.fork()
    if middle == 0:  # the "pool process": runs a job forever, reports its child's pid
        os.close(read_fd)

        def forever(*_: Any, **__: Any) -> None:
            while True:
                time.sleep(0.01)

        sandbox.run_pipeline = forever  # type: ignore[assignment]

        inherited = child_pids()

        def report() -> None:
            os.write(write_fd, (" ".join(map(str, child_pids() - inherited)) + "\n").encode())

        try:
            run(watch=report)
        finally:
            os._exit(0)
    os.close(write_fd)
    with os.fdopen(read_fd) as fh:
        pids = set()
        while not pids:
            pids = {int(p) for p in fh.readline().split()}
        os.kill(middle, signal.SIGKILL)
        os.waitpid(middle, 0)
    (grandchild,) = pids
    wait_for(lambda: not alive(grandchild), 5, what="the pipeline child to die with its parent")


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie awaiting its reaper is dead)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return not stat.read().rsplit(") ", 1)[1].startswith("Z")
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_the_128_mb_obj_of_face_lines_fails_in_a_small_cap() -> None:
    """The whole loader, not only the count, refuses 16M ``f 1 2 3`` lines inside 256 MiB
    over the fork's own size: mesh-too-large, not a memory limit."""
    from tests.pipeline.hostile_meshes import obj_16m_faces

    data = obj_16m_faces()
    err = failure(data=data, limits=Limits(memory_bytes=vm_size() + 256 * MIB))
    assert err.record["code"] == "mesh-too-large", err.record
    assert err.usage.peak_rss_bytes < vm_size() + 256 * MIB


def test_the_child_caps_its_blas_and_openmp_threads(monkeypatch: pytest.MonkeyPatch,
                                                    tmp_path: Any) -> None:
    """Limits.blas_threads caps every thread pool the child has loaded (numpy's BLAS at
    least), from AUTORAGDOLL_WORKER_BLAS_THREADS (default 1); unset leaves the libraries'
    own counts, and the calling process keeps its pools either way."""
    def pools(*_: Any, progress: Any = None, **__: Any) -> SimpleNamespace:
        info = json.dumps(threadpool_info()).encode()
        return SimpleNamespace(artifacts={"pools.json": info}, timings={"total": 0.0})

    monkeypatch.setattr(sandbox, "run_pipeline", pools)
    before = threadpool_info()
    assert any(p["user_api"] == "blas" for p in before)
    capped = json.loads(run(limits=Limits(blas_threads=1)).artifacts["pools.json"])
    assert {p["filepath"] for p in capped} >= {p["filepath"] for p in before}
    assert all(p["num_threads"] == 1 for p in capped), capped
    free = json.loads(run(limits=Limits()).artifacts["pools.json"])
    own = {p["filepath"]: p["num_threads"] for p in before}
    assert all(p["num_threads"] == own[p["filepath"]] for p in free if p["filepath"] in own)
    assert threadpool_info() == before
    assert limits_of(Settings(data_dir=tmp_path)).blas_threads == 1
    monkeypatch.setenv("AUTORAGDOLL_WORKER_BLAS_THREADS", "3")
    assert limits_of(Settings(data_dir=tmp_path)).blas_threads == 3
