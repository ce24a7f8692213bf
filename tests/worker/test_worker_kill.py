"""Kill tests of `autoragdoll serve`: SIGKILL of the serve parent leaves no worker behind;
after a whole-tree SIGKILL in Redis mode the running job reaches a final state within a
minute of the restart; a full disk (a small tmpfs as the data dir) answers 507 to uploads,
/readyz tells the truth, and once space returns no job is left running and the worker
serves again."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_stack import (
    FINAL,
    ApiServer,
    delete_prefix,
    sample_bytes,
    settings_kwargs,
    submit,
    wait_for,
    wait_status,
)

from autoragdoll.service.problems import problem_type

MESH = sample_bytes("humanoid", segments=8)
RECOVERY_WITHIN_S = 60.0
LEASE_S = 3.0
# The restarted deployment only reruns the job: nothing is timed against its stages.
RERUN_WITHOUT_DELAY = {"test_stage_delay_s": 0.0}


def serve(tmp: Path, name: str, kwargs: dict[str, Any]) -> ApiServer:
    """`autoragdoll serve` (API and worker) as its own process group."""
    server = ApiServer(kwargs, tmp / f"{name}.log")
    server.command = [sys.executable, "-m", "autoragdoll.service.serve", "serve",
                      "--port", str(server.port)]
    return server.start()


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid``."""
    out: set[int] = set()
    pending = [pid]
    while pending:
        p = pending.pop()
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    kids = {int(c) for c in fh.read().split()}
                pending += list(kids - out)
                out |= kids
        except FileNotFoundError:
            continue
    return {p for p in out if alive(p)}


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie is dead)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return not stat.read().rsplit(") ", 1)[1].startswith("Z")
    except (FileNotFoundError, ProcessLookupError):
        return False


def running_mid_pipeline(http: httpx.Client, job_id: str) -> dict[str, Any]:
    return wait_for(lambda: (j := http.get(f"/v1/jobs/{job_id}").json())["status"] == "running"
                    and j["stage"] not in (None, "mesh_loading") and j, 90,
                    what="the job mid-pipeline")


def kill_tree(server: ApiServer) -> None:
    assert server.proc is not None
    os.killpg(server.proc.pid, signal.SIGKILL)
    server.proc.wait(10)


def test_sigkill_of_serve_leaves_no_worker_and_the_job_reruns(tmp_path: Path) -> None:
    kwargs = settings_kwargs(tmp_path / "data", None, test_stage_delay_s=0.4)
    first = serve(tmp_path, "serve1", kwargs)
    assert first.proc is not None
    with httpx.Client(base_url=first.url, timeout=30) as http:
        job_id = submit(http, MESH).json()["id"]
        running_mid_pipeline(http, job_id)
        tree = wait_for(lambda: (t := descendants(first.proc.pid)) and len(t) >= 3 and t, 10,
                        what="worker, pool and pipeline processes")  # type: ignore[union-attr]
    first.proc.send_signal(signal.SIGKILL)  # the parent only, not its group
    first.proc.wait(10)
    wait_for(lambda: not any(alive(p) for p in tree), 10,
             what=f"worker processes {sorted(tree)} to die with serve")
    second = serve(tmp_path, "serve2", {**kwargs, **RERUN_WITHOUT_DELAY})
    try:
        with httpx.Client(base_url=second.url, timeout=30) as http:
            job = wait_status(http, job_id, FINAL, timeout=120)
            assert job["status"] == "succeeded" and job["attempts"] == 2, job
    finally:
        second.stop(graceful=False)  # test over: its data and prefix are discarded


def test_whole_tree_sigkill_in_redis_mode_recovers_within_a_minute(
        tmp_path: Path, redis_url: str) -> None:
    kwargs = settings_kwargs(tmp_path / "data", redis_url, test_stage_delay_s=0.4,
                             lease_s=LEASE_S)
    try:
        first = serve(tmp_path, "serve1", kwargs)
        with httpx.Client(base_url=first.url, timeout=30) as http:
            job_id = submit(http, MESH).json()["id"]
            running_mid_pipeline(http, job_id)
        kill_tree(first)  # API, worker, pool and pipeline: all at once
        second = serve(tmp_path, "serve2", {**kwargs, **RERUN_WITHOUT_DELAY})
        restarted = time.monotonic()
        try:
            with httpx.Client(base_url=second.url, timeout=30) as http:
                job = wait_status(http, job_id, FINAL, timeout=RECOVERY_WITHIN_S)
                assert time.monotonic() - restarted < RECOVERY_WITHIN_S
                assert job["status"] == "succeeded" and job["attempts"] == 2, job
                assert "requeued 1 job(s)" in (tmp_path / "serve2.log").read_text()
        finally:
            second.stop(graceful=False)  # test over: its data and prefix are discarded
    finally:
        delete_prefix(redis_url, kwargs["key_prefix"])


TMPFS_BYTES = 24 * 1024 * 1024
RUN_END_WITHIN_S = 60.0


def run_ended(log: Path, job_id: str) -> bool:
    """True once a Celery task that received ``job_id`` has returned (succeeded, raised or
    retried: any trace line of its task id after "received")."""
    text = log.read_text(errors="replace")
    tasks = re.findall(r"Task autoragdoll\.run_job\[([0-9a-f-]+)\] received[^\n]*" + job_id, text)
    return any(re.search(rf"Task autoragdoll\.run_job\[{t}\] (?!received)", text) for t in tasks)


@pytest.fixture()
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 24 MB tmpfs (root only; skipped where mounting is not allowed)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_BYTES}", "tmpfs",
                           str(mount)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(path: Path) -> Path:
    """Fill the file system of ``path`` completely; returns the filler file."""
    filler = path / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for size in (1 << 20, 4096, 1):  # then the last partial megabyte and page
            try:
                while True:
                    os.write(fd, bytes(size))
            except OSError:
                pass
    finally:
        os.close(fd)
    return filler


def test_full_disk_answers_507_and_recovers_when_space_returns(
        tmp_path: Path, small_disk: Path) -> None:
    data = small_disk / "data"
    kwargs = settings_kwargs(data, None, test_stage_delay_s=0.3, lease_s=LEASE_S)
    server = serve(tmp_path, "serve", kwargs)
    try:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            before = submit(http, MESH).json()["id"]
            assert wait_status(http, before, FINAL, timeout=120)["status"] == "succeeded"
            caught = submit(http, MESH).json()["id"]  # running when the disk fills
            running_mid_pipeline(http, caught)
            filler = fill(small_disk)
            r = submit(http, MESH)
            assert r.status_code == 507, r.text
            assert r.json()["type"] == problem_type("insufficient-storage")
            assert "Retry-After" in r.headers
            ready = http.get("/readyz")
            assert ready.status_code == 503 and ready.json()["checks"]["storage"] != "ok"
            wait_for(lambda: run_ended(tmp_path / "serve.log", caught), RUN_END_WITHIN_S,
                     what="the caught job's run to end while the disk is full")
            assert http.get("/readyz").status_code == 503
            filler.unlink()
            wait_for(lambda: http.get("/readyz").status_code == 200, 60, what="/readyz 200")
            job = wait_status(http, caught, FINAL, timeout=90)
            assert job["status"] in ("succeeded", "failed"), job
            if job["status"] == "failed":
                assert job["error"]["type"] == problem_type("insufficient-storage"), job
            listed = http.get("/v1/jobs").json()["items"]
            assert not [j for j in listed if j["status"] in ("running", "queued")], listed
            after = submit(http, MESH)
            assert after.status_code == 202, after.text
            done = wait_status(http, after.json()["id"], FINAL, timeout=120)
            assert done["status"] == "succeeded", done
    finally:
        kill_tree(server)


def test_the_supervisor_survives_a_failing_requeue_and_restarts_the_worker(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A full disk made `requeue_orphans` raise and the worker exit; the supervisor logs,
    starts the worker anyway and restarts it each time it dies (with a growing pause)."""
    import sqlite3

    from autoragdoll.service import serve as serve_module
    from autoragdoll.service.settings import Settings

    def full(_: Any) -> list[str]:
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(serve_module, "requeue_orphans", full)
    monkeypatch.setattr(serve_module, "WORKER_RESTART_PAUSE_S", 0.05)
    monkeypatch.setattr(serve_module, "worker_command",
                        lambda _: [sys.executable, "-c", "import sys; sys.exit(3)"])
    supervisor = serve_module.WorkerSupervisor(Settings(data_dir=tmp_path))
    supervisor.start()
    try:
        wait_for(lambda: supervisor.restarts >= 3, 10, what="three worker restarts")
        assert supervisor._thread.is_alive()
        wait_for(lambda: supervisor.proc is not None and supervisor.proc.poll() is not None,
                 5, what="a dead worker")
        with pytest.raises(RuntimeError, match="not running"):  # what /readyz reports
            supervisor.check()
    finally:
        supervisor.stop()
