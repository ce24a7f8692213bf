"""Server-Sent Events in-process (embedded store, no worker; the test plays the worker by
writing the store): one job's stream, the stream of the newest jobs, and their ends."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_stack import sample_bytes, settings_kwargs, submit

from autoragdoll.service.app import create_app
from autoragdoll.service.jobstore import QUEUED, RUNNING, SUCCEEDED, UNFINISHED, JobStore
from autoragdoll.service.settings import Settings

OBJ = sample_bytes("humanoid", segments=8)


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(**settings_kwargs(tmp_path / "data", None, events_poll_s=0.02,
                                          events_max_s=20.0))
    with TestClient(create_app(settings)) as c:
        yield c


def _store(client: TestClient) -> JobStore:
    return client.app.state.store  # type: ignore[attr-defined,no-any-return]


def parse_events(lines: Iterator[str], *, stop: int | None = None) -> list[tuple[str, Any]]:
    """(event, data) pairs of a text/event-stream, until it ends or ``stop`` events came."""
    out: list[tuple[str, Any]] = []
    event, data = "message", []
    for line in lines:
        if line == "":
            if data:
                out.append((event, json.loads("\n".join(data))))
                if stop is not None and len(out) >= stop:
                    break
            event, data = "message", []
        elif line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())
    return out


def _play_worker(store: JobStore, job_id: str, stages: list[str], pause: float = 0.1) -> threading.Thread:
    def run() -> None:
        time.sleep(pause)
        store.update(job_id, expect={QUEUED}, changes={"status": RUNNING, "started_at": time.time()})
        for i, stage in enumerate(stages):
            time.sleep(pause)
            store.update(job_id, expect={RUNNING}, changes={"stage": stage, "stage_index": i,
                                                             "stage_total": len(stages)})
        time.sleep(pause)
        store.update(job_id, expect=UNFINISHED, changes={
            "status": SUCCEEDED, "finished_at": time.time(), "timings": {"stages": {}, "total": 0.0},
            "artifacts": {}})

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_job_stream_sends_every_change_and_ends_when_the_job_finishes(client: TestClient) -> None:
    job_id = submit(client, OBJ).json()["id"]
    stages = ["mesh_loading", "projection", "silhouette"]
    worker = _play_worker(_store(client), job_id, stages)
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        assert r.headers["cache-control"] == "no-cache"
        events = parse_events(r.iter_lines())  # returns only because the stream ends
    worker.join()
    assert {e for e, _ in events} == {"job"}
    jobs = [d for _, d in events]
    assert all(j["id"] == job_id for j in jobs)
    assert jobs[0]["status"] == "queued" and jobs[-1]["status"] == "succeeded"
    seen_stages = [j["stage"] for j in jobs if j["status"] == "running" and j["stage"]]
    assert seen_stages == stages  # each change once, in order
    progress = [j["progress"] for j in jobs]
    assert progress == sorted(progress) and progress[-1] == 1.0
    # The last event is exactly what GET answers.
    assert jobs[-1] == client.get(f"/v1/jobs/{job_id}").json()


def test_finished_job_stream_sends_one_event_and_ends(client: TestClient) -> None:
    job_id = submit(client, OBJ).json()["id"]
    client.delete(f"/v1/jobs/{job_id}")  # canceled: final
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        events = parse_events(r.iter_lines())
    assert [(e, d["status"]) for e, d in events] == [("job", "canceled")]


def test_job_stream_of_unknown_job_is_404_problem(client: TestClient) -> None:
    r = client.get("/v1/jobs/" + "0" * 32 + "/events")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"


def test_job_stream_reports_deletion(client: TestClient) -> None:
    job_id = submit(client, OBJ).json()["id"]
    store = _store(client)
    threading.Timer(0.2, store.delete, args=(job_id,)).start()
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        events = parse_events(r.iter_lines())
    assert events[0][0] == "job" and events[-1] == ("deleted", {"id": job_id})


def test_jobs_stream_sends_current_jobs_new_ones_changes_and_deletions(client: TestClient) -> None:
    first = submit(client, OBJ).json()["id"]
    store = _store(client)

    def later() -> None:
        time.sleep(0.2)
        second = submit(client, OBJ).json()["id"]
        time.sleep(0.2)
        store.update(first, expect={QUEUED}, changes={"status": RUNNING, "stage": "projection"})
        time.sleep(0.2)
        client.delete(f"/v1/jobs/{second}")  # queued: canceled
        time.sleep(0.2)
        client.delete(f"/v1/jobs/{second}")  # canceled: deleted

    thread = threading.Thread(target=later, daemon=True)
    thread.start()
    with client.stream("GET", "/v1/events?max_s=3") as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        events = parse_events(r.iter_lines(), stop=5)
    thread.join()
    kinds = [(e, d["id"], d.get("status")) for e, d in events]
    assert kinds[0] == ("job", first, "queued")
    second = kinds[1][1]
    assert kinds[1:] == [("job", second, "queued"), ("job", first, "running"),
                         ("job", second, "canceled"), ("deleted", second, None)]


def test_jobs_stream_ends_after_max_s(client: TestClient) -> None:
    start = time.monotonic()
    with client.stream("GET", "/v1/events?max_s=0.5") as r:
        events = parse_events(r.iter_lines())
    assert events == [] and 0.4 < time.monotonic() - start < 5.0
    assert client.get("/v1/events?limit=0").status_code == 422


def test_jobs_stream_is_scoped_to_the_callers_tenant(tmp_path: Path) -> None:
    from autoragdoll.service.tenants import new_key, open_access_store

    settings = Settings(**settings_kwargs(tmp_path / "data", None, events_poll_s=0.02))
    keys = {}
    for name, tenant, admin in (("a", "a", False), ("b", "b", False), ("admin", "ops", True)):
        plaintext, record = new_key(tenant, admin=admin)
        open_access_store(settings).add_key(record)
        keys[name] = {"Authorization": f"Bearer {plaintext}"}
    with TestClient(create_app(settings)) as c:
        ids = {name: c.post("/v1/jobs", files={"file": ("f.obj", OBJ)}, headers=keys[name]).json()["id"]
               for name in ("a", "b")}

        def seen(who: str) -> set[str]:
            with c.stream("GET", "/v1/events?max_s=0.5", headers=keys[who]) as r:
                assert r.status_code == 200
                return {d["id"] for _, d in parse_events(r.iter_lines())}

        assert seen("a") == {ids["a"]} and seen("b") == {ids["b"]}
        assert seen("admin") == set(ids.values())
        assert c.get("/v1/events").status_code == 401  # keys exist: no open mode
        assert c.get(f"/v1/jobs/{ids['a']}/events", headers=keys["b"]).status_code == 404
