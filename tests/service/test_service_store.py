"""Job stores (Redis and SQLite, one interface) and local storage: compare-and-set under
contention, listing (also while jobs are inserted), expiry and orphan sweeps, atomic writes."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_stack import delete_prefix

from autoragdoll.service.jobstore import (
    CANCELED,
    QUEUED,
    RUNNING,
    SUCCEEDED,
    UNFINISHED,
    JobRecord,
    JobStore,
    RedisJobStore,
    SqliteJobStore,
    new_job_id,
)
from autoragdoll.service.retention import sweep, sweep_orphans
from autoragdoll.service.storage import TEMP_PREFIX, LocalStorage

CONTENDERS = 8
ORPHAN_GRACE_S = 600.0


@pytest.fixture(params=["redis", "sqlite"])
def store(request: pytest.FixtureRequest, tmp_path: Path, redis_url: str) -> Iterator[JobStore]:
    if request.param == "sqlite":
        yield SqliteJobStore(tmp_path / "jobs.sqlite")
        return
    prefix = f"ardtstore{id(request)}"
    yield RedisJobStore.from_url(redis_url, prefix)
    delete_prefix(redis_url, prefix)


def _job(offset: float = 0.0) -> JobRecord:
    now = time.time() + offset
    return JobRecord(id=new_job_id(now), status=QUEUED, filename="a.obj", file_type="obj",
                     size=1, options={"seed": 1}, created_at=now)


def test_round_trip_and_unknown_id(store: JobStore) -> None:
    job = _job()
    store.create(job)
    assert store.get(job.id) == job
    assert store.get(new_job_id()) is None
    assert store.update(new_job_id(), expect=UNFINISHED, changes={"status": RUNNING}) is None


def test_compare_and_set_has_exactly_one_winner(store: JobStore) -> None:
    job = _job()
    store.create(job)
    wins: list[str] = []
    barrier = threading.Barrier(CONTENDERS)

    def claim(i: int) -> None:
        barrier.wait()
        got = store.update(job.id, expect={QUEUED}, new_attempt=True,
                           changes={"status": RUNNING, "token": f"t{i}"})
        if got is not None:
            wins.append(got.token)

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(CONTENDERS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    final = store.get(job.id)
    assert len(wins) == 1 and final is not None
    assert final.token == wins[0] and final.attempts == 1 and final.status == RUNNING


def test_token_guards_updates_of_a_running_job(store: JobStore) -> None:
    job = _job()
    store.create(job)
    store.update(job.id, expect={QUEUED}, changes={"status": RUNNING, "token": "mine"})
    assert store.update(job.id, expect={RUNNING}, token="stale", changes={"stage": "x"}) is None
    done = store.update(job.id, expect={RUNNING}, token="mine", changes={"status": SUCCEEDED})
    assert done is not None and done.status == SUCCEEDED
    assert store.update(job.id, expect=UNFINISHED, changes={"status": CANCELED}) is None
    assert store.get(job.id).status == SUCCEEDED  # type: ignore[union-attr]


def test_listing_is_newest_first_with_cursor_and_status(store: JobStore) -> None:
    jobs = [_job(i * 0.01) for i in range(7)]
    for j in jobs:
        store.create(j)
    store.update(jobs[3].id, expect={QUEUED}, changes={"status": CANCELED})
    seen, cursor = [], None
    while page := store.list(status=None, cursor=cursor, limit=3):
        seen += [j.id for j in page]
        cursor = page[-1].id
    assert seen == [j.id for j in reversed(jobs)]
    assert [j.id for j in store.list(status=CANCELED, cursor=None, limit=10)] == [jobs[3].id]
    queued = [j.id for j in store.list(status=QUEUED, cursor=None, limit=10)]
    assert queued == [j.id for j in reversed(jobs) if j.id != jobs[3].id]


def test_sweep_deletes_expired_jobs_and_files_only(store: JobStore, tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path / "blobs")
    old, fresh, running = _job(), _job(0.01), _job(0.02)
    now = time.time()
    for j in (old, fresh, running):
        store.create(j)
        storage.put(j.id, "input.obj", b"v 0 0 0\n")
    store.update(old.id, expect={QUEUED}, changes={"status": SUCCEEDED, "expires_at": now - 1})
    store.update(fresh.id, expect={QUEUED}, changes={"status": SUCCEEDED, "expires_at": now + 60})
    assert sweep(store, storage, now=now) == 1
    assert store.get(old.id) is None and storage.names(old.id) == []
    assert store.get(fresh.id) is not None and storage.names(fresh.id) == ["input.obj"]
    assert store.get(running.id) is not None
    assert store.list(status=SUCCEEDED, cursor=None, limit=10)[0].id == fresh.id
    assert sweep(store, storage, now=now) == 0


def test_local_storage_writes_atomically_and_refuses_paths(tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path)
    job_id = new_job_id()
    storage.put(job_id, "a.json", b"first")
    storage.put(job_id, "a.json", b"second version")
    (tmp_path / job_id / f"{TEMP_PREFIX}crashed").write_bytes(b"partial")
    assert storage.names(job_id) == ["a.json"]
    assert storage.get(job_id, "a.json") == b"second version"
    assert b"".join(storage.iter_range(job_id, "a.json", 7, 13)) == b"version"
    storage.discard_partial(job_id)
    assert sorted(p.name for p in (tmp_path / job_id).iterdir()) == ["a.json"]
    for bad in ("../x", "/etc/passwd", ".hidden", "a\\b"):
        with pytest.raises(ValueError):
            storage.put(job_id, bad, b"x")
    with pytest.raises(ValueError):
        storage.get("../etc", "passwd")
    storage.delete(job_id)
    assert storage.names(job_id) == []
    storage.ping()


def page_through(store: JobStore, *, status: str | None, limit: int) -> list[str]:
    """Every id the cursor walk returns, in order."""
    seen: list[str] = []
    cursor = None
    while page := store.list(status=status, cursor=cursor, limit=limit):
        seen += [j.id for j in page]
        cursor = page[-1].id
    return seen


@pytest.mark.parametrize("status", [None, CANCELED])
def test_cursor_walk_under_concurrent_inserts_has_no_duplicates_or_skips(
        store: JobStore, status: str | None) -> None:
    """Pages of 4 over 40 jobs while another thread inserts (and cancels every other one of)
    jobs whose ids fall between, above and below the cursor."""
    existing = [_job(i * 0.005) for i in range(40)]
    for i, j in enumerate(existing):
        store.create(j)
        if i % 3 == 0:
            store.update(j.id, expect={QUEUED}, changes={"status": CANCELED})
    wanted = {j.id for i, j in enumerate(existing) if status is None or i % 3 == 0}
    stop, inserted = threading.Event(), []

    def insert() -> None:
        while not stop.is_set():
            j = _job()
            store.create(j)
            if len(inserted) % 2:
                store.update(j.id, expect={QUEUED}, changes={"status": CANCELED})
            inserted.append(j.id)

    thread = threading.Thread(target=insert)
    thread.start()
    try:
        seen = page_through(store, status=status, limit=4)
    finally:
        stop.set()
        thread.join()
    assert len(inserted) > 0
    assert len(seen) == len(set(seen)), "a job was listed twice"
    assert seen == sorted(seen, reverse=True), "pages are not newest first"
    assert wanted <= set(seen), f"skipped {sorted(wanted - set(seen))}"
    assert set(seen) - wanted <= set(inserted)
    if status is not None:
        assert all(store.get(i).status == status for i in seen)  # type: ignore[union-attr]


def test_known_names_the_ids_with_records(store: JobStore) -> None:
    jobs = [_job(i * 0.01) for i in range(3)]
    for j in jobs[:2]:
        store.create(j)
    assert store.known([j.id for j in jobs]) == {jobs[0].id, jobs[1].id}
    assert store.known([]) == set()


def _age(path: Path, seconds: float) -> None:
    then = time.time() - seconds
    os.utime(path, (then, then))


def test_orphan_sweep_removes_old_files_without_a_record_only(store: JobStore,
                                                              tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path / "blobs")
    owned, orphan, in_flight = _job(), _job(0.01), _job(0.02)
    store.create(owned)
    for j in (owned, orphan, in_flight):
        storage.put(j.id, "input.obj", b"v 0 0 0\n")
    for j in (owned, orphan):
        _age(storage.root / j.id, 2 * ORPHAN_GRACE_S)
    assert storage.jobs_before(time.time() - ORPHAN_GRACE_S) == sorted([owned.id, orphan.id])
    assert sweep_orphans(store, storage, grace_s=ORPHAN_GRACE_S) == 1
    assert storage.names(orphan.id) == []
    assert storage.names(owned.id) == ["input.obj"]  # its record exists
    assert storage.names(in_flight.id) == ["input.obj"]  # younger than the grace period
    assert sweep_orphans(store, storage, grace_s=ORPHAN_GRACE_S) == 0


def test_caps_hold_under_concurrent_creates(tmp_path, redis_url) -> None:
    """20 threads creating jobs of one tenant at once: exactly the cap gets in, in both
    stores; the queue cap counts every tenant."""
    import threading

    from service_stack import delete_prefix

    from autoragdoll.service.jobstore import (
        Caps,
        JobRecord,
        OverCap,
        RedisJobStore,
        SqliteJobStore,
        new_job_id,
    )

    prefix = "ardt-caps-" + new_job_id()[:8]
    stores = [SqliteJobStore(tmp_path / "jobs.sqlite"), RedisJobStore.from_url(redis_url, prefix)]
    try:
        for store in stores:
            created, refused = [], []

            def one(tenant: str, store=store, created=created, refused=refused) -> None:
                job = JobRecord(id=new_job_id(), status="queued", filename="a.obj", file_type="obj",
                                size=1, options={}, created_at=0.0, tenant=tenant)
                try:
                    store.create(job, Caps(tenant_active=5, queued=8))
                    created.append(tenant)
                except OverCap as exc:
                    refused.append(exc.which)

            threads = [threading.Thread(target=one, args=("a" if i < 20 else "b",)) for i in range(30)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            name = type(store).__name__
            assert len(created) == 8 and max(created.count("a"), created.count("b")) <= 5, name
            assert store.count({"queued"}) == 8
            assert store.count({"queued"}, tenant="a") == created.count("a")
            assert set(refused) <= {"tenant", "queue"} and len(refused) == 22
    finally:
        delete_prefix(redis_url, prefix)
