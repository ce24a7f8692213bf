"""Embedded mode end to end: ``autoragdoll serve`` with no Redis runs the API and a real
Celery worker on a SQLite queue and job store in the data dir; jobs survive a stop, and a
crash of everything (SIGKILL) mid-job."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from typing import Any

import httpx
from service_stack import (
    FINAL,
    ApiServer,
    direct_artifacts,
    sample_bytes,
    settings_kwargs,
    submit,
    wait_for,
    wait_status,
)

MESH = sample_bytes("humanoid", segments=8)


def _serve(tmp: Path, data: Path, name: str, kwargs: dict[str, Any]) -> ApiServer:
    server = ApiServer(kwargs, tmp / f"{name}.log")
    server.command = [sys.executable, "-m", "autoragdoll.service.serve", "serve", "--port", str(server.port),
                      "--data-dir", str(data)]
    return server.start()


def test_embedded_serve_runs_jobs_persistently(tmp_path: Path) -> None:
    data = tmp_path / "data"
    kwargs = settings_kwargs(data, None, test_stage_delay_s=0.15)  # one queue name for all
    first = _serve(tmp_path, data, "serve1", kwargs)
    try:
        with httpx.Client(base_url=first.url, timeout=30) as http:
            assert http.get("/readyz").json()["status"] == "ready"
            ids = [submit(http, MESH).json()["id"] for _ in range(3)]
    finally:
        first.stop()  # graceful stop with jobs still queued
    assert (data / "broker.sqlite").is_file() and (data / "jobs.sqlite").is_file()

    second = _serve(tmp_path, data, "serve2", kwargs)
    try:
        with httpx.Client(base_url=second.url, timeout=30) as http:
            jobs = [wait_status(http, i, FINAL, timeout=120) for i in ids]
            assert [j["status"] for j in jobs] == ["succeeded"] * 3, jobs
            direct = direct_artifacts(MESH, "obj")
            for art in jobs[0]["artifacts"]:
                if art["name"] != "timings.json":
                    assert http.get(art["href"]).content == direct[art["name"]]
            crash_id = submit(http, MESH).json()["id"]
            wait_for(lambda: http.get(f"/v1/jobs/{crash_id}").json()["stage"] in
                     ("silhouette", "triangulation", "chordal_axis"), 60, what="job mid-run")
    finally:
        assert second.proc is not None
        os.killpg(second.proc.pid, signal.SIGKILL)  # API, worker and pool: all gone at once
        second.proc.wait(10)

    # the rerun needs no stage delay: nothing is timed against its stages
    third = _serve(tmp_path, data, "serve3", {**kwargs, "test_stage_delay_s": 0.0})
    try:
        with httpx.Client(base_url=third.url, timeout=30) as http:
            job = wait_status(http, crash_id, FINAL, timeout=120)
            assert job["status"] == "succeeded" and job["attempts"] == 2, job
    finally:
        third.stop(graceful=False)  # test over: its data dir is discarded
