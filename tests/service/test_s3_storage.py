"""The Storage contract on both backends (local directory, S3 on a real SeaweedFS), and the
API on S3: uploads land in the bucket and nowhere on disk, an unreachable store is a typed
503, and the settings parse ``s3://BUCKET[/PREFIX]``."""

from __future__ import annotations

import hashlib
import io
import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from s3_stack import client, delete_all, keys, pending_uploads, s3_kwargs
from service_stack import free_port, sample_bytes, settings_kwargs, submit

from autoragdoll.service.app import create_app
from autoragdoll.service.jobstore import JobRecord, new_job_id, open_store
from autoragdoll.service.problems import problem_type
from autoragdoll.service.retention import sweep, sweep_orphans
from autoragdoll.service.s3storage import S3Storage, make_client
from autoragdoll.service.settings import MIB, Settings
from autoragdoll.service.storage import LocalStorage, Storage, StorageUnavailable, open_storage

JOB = "0123456789abcdef0123456789abcdef"


@pytest.fixture(params=["local", "s3"])
def storage(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Storage]:
    if request.param == "local":
        yield LocalStorage(tmp_path / "jobs")
        return
    endpoint = request.getfixturevalue("s3_endpoint")
    kwargs = s3_kwargs(endpoint, bucket="ardt-" + secrets.token_hex(6))  # fresh bucket
    settings = Settings(data_dir=tmp_path / "data", s3_part_bytes=5 * MIB, **kwargs)
    s3 = open_storage(settings)
    assert isinstance(s3, S3Storage)
    yield s3
    delete_all(endpoint, kwargs["artifact_store"])
    assert not (tmp_path / "data").exists(), "the S3 backend wrote to the data dir"


def test_fresh_store_is_empty(storage: Storage) -> None:
    """Before anything is written (S3: the bucket does not exist yet) the store lists empty."""
    assert storage.names(JOB) == []
    assert storage.jobs_before(time.time() + 60) == []
    storage.discard_partial(JOB)
    with pytest.raises(FileNotFoundError):
        storage.get(JOB, "input.obj")


def test_blobs_round_trip_with_ranges_listing_and_deletion(storage: Storage) -> None:
    blob = bytes(range(256)) * 1000
    storage.put(JOB, "rigged.glb", blob)
    storage.put(JOB, "ragdoll.json", b"{}")
    storage.put(JOB, "ragdoll.json", b'{"v": 2}')  # replaced whole
    assert storage.get(JOB, "rigged.glb") == blob
    assert storage.get(JOB, "ragdoll.json") == b'{"v": 2}'
    assert b"".join(storage.iter_range(JOB, "rigged.glb", 1000, 300_999)) == blob[1000:301_000]
    assert b"".join(storage.iter_range(JOB, "rigged.glb", 5, 5)) == blob[5:6]
    assert storage.names(JOB) == ["ragdoll.json", "rigged.glb"]
    assert storage.names("f" * 32) == []
    with pytest.raises(FileNotFoundError):
        storage.get(JOB, "missing.json")
    with pytest.raises(ValueError):
        storage.put(JOB, "../escape", b"x")
    with pytest.raises(ValueError):
        storage.put("../" + JOB, "a", b"x")
    storage.delete(JOB)
    storage.delete(JOB)  # no error when absent
    assert storage.names(JOB) == []
    storage.ping()


def test_streamed_upload_larger_than_a_part(storage: Storage) -> None:
    blob = hashlib.sha256(b"seed").digest() * (6 * MIB // 32 + 7)  # > one 5 MiB part
    src = io.BytesIO(b"HEAD" + blob)
    src.read(4)  # streams from the current position
    assert storage.put_file(JOB, "input.obj", src) == len(blob)
    assert storage.get(JOB, "input.obj") == blob
    assert storage.names(JOB) == ["input.obj"]


def test_retention_listing_sees_job_age(storage: Storage) -> None:
    storage.put(JOB, "input.obj", b"v 0 0 0\n")
    assert storage.jobs_before(time.time() + 60) == [JOB]
    assert storage.jobs_before(time.time() - 3600) == []


def test_s3_discards_what_a_killed_writer_left(s3_endpoint: str, tmp_path: Path) -> None:
    """A temp key (upload done, never published) and an incomplete multipart upload are
    invisible to names() and removed by discard_partial()."""
    kwargs = s3_kwargs(s3_endpoint)
    storage = open_storage(Settings(data_dir=tmp_path, **kwargs))
    assert isinstance(storage, S3Storage)
    storage.put(JOB, "input.obj", b"v 0 0 0\n")
    c, job_prefix = client(s3_endpoint), storage.key(JOB, "x")[:-1]
    c.put_object(Bucket=storage.bucket, Key=job_prefix + ".tmp-abc-rigged.glb", Body=b"half")
    upload = c.create_multipart_upload(Bucket=storage.bucket, Key=job_prefix + ".tmp-def-big")
    c.upload_part(Bucket=storage.bucket, Key=job_prefix + ".tmp-def-big", PartNumber=1,
                  UploadId=upload["UploadId"], Body=b"p" * (5 * MIB))
    assert storage.names(JOB) == ["input.obj"]
    assert pending_uploads(s3_endpoint, kwargs["artifact_store"])
    storage.discard_partial(JOB)
    assert keys(s3_endpoint, kwargs["artifact_store"]) == [f"{JOB}/input.obj"]
    assert pending_uploads(s3_endpoint, kwargs["artifact_store"]) == []
    storage.delete(JOB)


def test_unreachable_store_raises_storage_unavailable(tmp_path: Path) -> None:
    dead = Settings(data_dir=tmp_path, artifact_store="s3://b-u-c/k",
                    s3_endpoint_url=f"http://127.0.0.1:{free_port()}")
    storage = S3Storage(make_client(dead, attempts=1), dead.s3_bucket, dead.s3_prefix)
    for call in (storage.ping, lambda: storage.get(JOB, "a"), lambda: storage.put(JOB, "a", b"x"),
                 lambda: storage.names(JOB), lambda: storage.jobs_before(time.time())):
        with pytest.raises(StorageUnavailable):
            call()


def test_artifact_store_setting_parses_bucket_and_prefix() -> None:
    s = Settings(artifact_store="s3://bucket/a/b/")
    assert (s.s3_bucket, s.s3_prefix) == ("bucket", "a/b/")
    assert Settings(artifact_store="s3://bucket").s3_prefix == ""
    assert Settings(artifact_store="").artifact_store is None
    for bad in ("bucket/prefix", "s3://", "s3:///x", "file:///tmp"):
        with pytest.raises(ValueError, match="s3://BUCKET"):
            Settings(artifact_store=bad)


def _app(tmp_path: Path, **kwargs: Any) -> TestClient:
    return TestClient(create_app(Settings(**settings_kwargs(tmp_path / "data", None, **kwargs))))


def test_api_streams_uploads_into_the_bucket(s3_endpoint: str, tmp_path: Path) -> None:
    store = s3_kwargs(s3_endpoint)
    mesh = sample_bytes("humanoid", segments=8)
    with _app(tmp_path, **store) as api:
        assert api.get("/readyz").json()["checks"]["storage"] == "ok"
        job_id = submit(api, mesh).json()["id"]
    assert keys(s3_endpoint, store["artifact_store"]) == [f"{job_id}/input.obj"]
    storage = open_storage(Settings(data_dir=tmp_path / "other", **store))
    assert storage.get(job_id, "input.obj") == mesh
    assert not (tmp_path / "data" / "jobs").exists()  # embedded queue/store only
    delete_all(s3_endpoint, store["artifact_store"])


def test_api_answers_503_while_the_store_is_unreachable(tmp_path: Path) -> None:
    store = {"artifact_store": "s3://gone-bucket/x", "s3_endpoint_url": f"http://127.0.0.1:{free_port()}"}
    with _app(tmp_path, **store) as api:
        ready = api.get("/readyz")
        assert ready.status_code == 503
        assert "StorageUnavailable" in ready.json()["checks"]["storage"]
        answer = submit(api, sample_bytes("humanoid", segments=8))
        assert answer.status_code == 503, answer.text
        assert answer.headers["content-type"].startswith("application/problem+json")
        assert answer.json()["type"] == problem_type("storage-unavailable")
        assert "Retry-After" in answer.headers
        assert api.get("/v1/jobs").json()["items"] == []  # nothing half-accepted


def test_retention_and_orphan_sweep_work_on_the_bucket(s3_endpoint: str, tmp_path: Path) -> None:
    """Expired jobs lose their objects; objects no record owns go after the grace period;
    a young orphan (a submission in flight) and a live job stay."""
    store_url = s3_kwargs(s3_endpoint)
    settings = Settings(**settings_kwargs(tmp_path / "data", None, **store_url))
    store, storage = open_store(settings), open_storage(settings)
    now = time.time()
    ids = {name: new_job_id(now - 10) for name in ("live", "expired", "orphan")}
    for name, job_id in ids.items():
        storage.put(job_id, "input.obj", b"v 0 0 0\n")
        if name != "orphan":
            expires = now - 1 if name == "expired" else now + 3600
            store.create(JobRecord(id=job_id, status="queued", filename="a.obj", file_type="obj",
                                   size=8, options={}, created_at=now))
            store.update(job_id, expect={"queued"}, changes={"status": "succeeded",
                                                               "expires_at": expires})
    assert sweep_orphans(store, storage, grace_s=3600) == 0  # all younger than the grace
    assert sweep(store, storage) == 1
    assert sweep_orphans(store, storage, grace_s=0.0, now=now + 5) == 1
    left = keys(s3_endpoint, store_url["artifact_store"])
    assert left == [f"{ids['live']}/input.obj"]
    delete_all(s3_endpoint, store_url["artifact_store"])
