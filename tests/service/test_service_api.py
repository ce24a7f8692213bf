"""The HTTP surface in-process (embedded store and queue, no worker): validation, problem
documents, headers, listing, cancel/delete, CORS, and the committed OpenAPI spec."""

from __future__ import annotations

import base64
import json
import struct
import threading
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_stack import free_port, sample_bytes, settings_kwargs, submit

from autoragdoll.service.api.errors import ProblemError
from autoragdoll.service.api.routes.artifacts import parse_range
from autoragdoll.service.app import create_app
from autoragdoll.service.jobstore import JobRecord, new_job_id
from autoragdoll.service.openapi_dump import SPEC_PATH, current_spec, render
from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem_type
from autoragdoll.service.settings import Settings

OBJ = sample_bytes("humanoid", segments=8)


def _glb() -> bytes:
    return sample_bytes("humanoid", segments=8, file_type="glb")


def _gltf_with_uri(kind: str, uri: str) -> bytes:
    """A .gltf whose buffer (or image) refers to ``uri``."""
    inline = "data:application/octet-stream;base64," + base64.b64encode(bytes(12)).decode()
    doc = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": 12, "uri": inline}]}
    if kind == "buffers":
        doc["buffers"] = [{"byteLength": 12, "uri": uri}]
    else:
        doc["images"] = [{"uri": uri}]
    return json.dumps(doc).encode()


BAD_UPLOADS = {
    "empty file": ("a.obj", b"", 422, "empty-mesh"),
    "random bytes": ("a.bin", bytes(range(256)) * 40, 415, "unsupported-format"),
    "random bytes named glb": ("a.glb", b"\x00\xff" * 300, 422, "unreadable-mesh"),
    "truncated glb": ("a.glb", None, 422, "unreadable-mesh"),
    "gltf file: buffer": ("a.gltf", _gltf_with_uri("buffers", "file:///etc/passwd"), 422,
                          "external-reference"),
    "gltf http: buffer": ("a.gltf", _gltf_with_uri("buffers", "http://127.0.0.1:9/x.bin"), 422,
                          "external-reference"),
    "gltf relative image": ("a.gltf", _gltf_with_uri("images", "../../x.png"), 422,
                            "external-reference"),
    "path traversal name": ("../../etc/passwd.obj", OBJ, 400, "invalid-filename"),
    "windows path name": ("..\\..\\x.obj", OBJ, 400, "invalid-filename"),
}


@pytest.mark.parametrize("case", list(BAD_UPLOADS))
def test_bad_upload_is_problem_json_and_service_keeps_serving(api: TestClient, case: str) -> None:
    name, data, status, code = BAD_UPLOADS[case]
    if data is None:
        glb = _glb()
        data = glb[: len(glb) // 2]
    r = submit(api, data, name)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    body = r.json()
    assert body["type"] == problem_type(code) and body["status"] == status and body["detail"]
    assert "location" not in r.headers
    assert api.get("/v1/jobs").json()["items"] == []  # nothing was enqueued
    assert submit(api, OBJ).status_code == 202  # and the service still accepts good input


@pytest.mark.parametrize("options, fragment", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('{"bogus": 1}', "options"),
    ('{"outline_points": 5}', "options"),
])
def test_bad_options_are_422(api: TestClient, options: str, fragment: str) -> None:
    r = api.post("/v1/jobs", files={"file": ("a.obj", OBJ)}, data={"options": options})
    assert r.status_code == 422 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    body = r.json()
    assert body["type"] == problem_type("invalid-request")
    assert fragment in body["detail"] or any(fragment in str(e["loc"]) for e in body["errors"])


def test_file_over_limit_is_413(api: TestClient, api_settings: Settings) -> None:
    big = b"v 0 0 0\n" * (api_settings.max_upload_bytes // 8 + 10)
    r = submit(api, big)
    assert r.status_code == 413 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE


def test_missing_file_field_is_422(api: TestClient) -> None:
    r = api.post("/v1/jobs", data={"options": "{}"})
    assert r.status_code == 422 and r.json()["type"] == problem_type("invalid-request")


def test_submit_answers_202_with_location_retry_after_and_etag(api: TestClient) -> None:
    r = submit(api, OBJ, "figure.OBJ", options={"seed": 3, "shape": "box"})
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}" == job["links"]["self"]
    assert int(r.headers["retry-after"]) >= 1
    assert job["status"] == "queued" and job["format"] == "obj" and job["size"] == len(OBJ)
    assert job["options"]["seed"] == 3 and job["options"]["shape"] == "box"
    assert job["options"]["up_axis"] == "+y"  # defaults filled in
    assert job["attempts"] == 0 and job["artifacts"] == [] and job["error"] is None
    g = api.get(r.headers["location"])
    assert g.status_code == 200 and g.json() == job
    etag = g.headers["etag"]
    assert g.headers["retry-after"]
    for tag in (etag, f"W/{etag}", f'"other", {etag}', "*"):
        n = api.get(r.headers["location"], headers={"If-None-Match": tag})
        assert n.status_code == 304 and n.headers["etag"] == etag and not n.content
    assert api.get(r.headers["location"], headers={"If-None-Match": '"x"'}).status_code == 200


def test_list_pages_newest_first_and_filters_by_status(api: TestClient) -> None:
    ids = [submit(api, OBJ).json()["id"] for _ in range(5)]
    for job_id in ids[:2]:
        assert api.delete(f"/v1/jobs/{job_id}").json()["status"] == "canceled"
    seen, cursor = [], None
    while True:
        page = api.get("/v1/jobs", params={"limit": 2, **({"cursor": cursor} if cursor else {})})
        body = page.json()
        seen += [j["id"] for j in body["items"]]
        cursor = body["next_cursor"]
        if not cursor:
            break
        assert body["links"]["next"].startswith("/v1/jobs?cursor=")
    assert seen == ids[::-1]
    canceled = api.get("/v1/jobs", params={"status": "canceled"}).json()["items"]
    assert {j["id"] for j in canceled} == set(ids[:2])
    queued = api.get("/v1/jobs", params={"status": "queued"}).json()["items"]
    assert [j["id"] for j in queued] == ids[:1:-1]
    for params in ({"status": "bogus"}, {"cursor": "../x"}, {"limit": 0}):
        bad = api.get("/v1/jobs", params=params)
        assert bad.status_code == 422 and bad.headers["content-type"] == PROBLEM_MEDIA_TYPE


def test_delete_cancels_queued_job_then_deletes_it_with_files(
        api: TestClient, api_settings: Settings) -> None:
    job = submit(api, OBJ).json()
    job_dir = api_settings.storage_dir / job["id"]
    assert (job_dir / "input.obj").read_bytes() == OBJ
    c = api.delete(f"/v1/jobs/{job['id']}")
    assert c.status_code == 200 and c.json()["status"] == "canceled" and c.json()["finished_at"]
    assert "retry-after" not in c.headers
    a = api.get(f"/v1/jobs/{job['id']}/artifacts/rigged.glb")
    assert a.status_code == 409 and a.json()["type"] == problem_type("job-not-succeeded")
    assert api.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert api.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert not job_dir.exists()
    assert api.delete(f"/v1/jobs/{job['id']}").status_code == 404


def test_artifact_of_unfinished_job_is_409_with_retry_after(api: TestClient) -> None:
    job = submit(api, OBJ).json()
    r = api.get(f"/v1/jobs/{job['id']}/artifacts/ragdoll.json")
    assert r.status_code == 409 and r.headers["retry-after"]
    assert r.json()["type"] == problem_type("job-not-finished")
    assert api.get(f"/v1/jobs/{job['id']}/artifacts/passwd").status_code == 409


@pytest.mark.parametrize("path", ["/v1/jobs/" + "0" * 32, "/v1/jobs/nope", "/v1/jobs/%2e%2e",
                                  "/v1/jobs/" + "0" * 32 + "/artifacts/rigged.glb", "/nowhere"])
def test_unknown_ids_and_paths_are_404_problems(api: TestClient, path: str) -> None:
    r = api.get(path)
    assert r.status_code == 404 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert r.json()["type"] == problem_type("not-found")


def test_wrong_method_is_405_problem(api: TestClient) -> None:
    r = api.put("/v1/jobs")
    assert r.status_code == 405 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE


def test_cors_lets_a_dashboard_upload_and_read_location(api: TestClient) -> None:
    origin = "https://dash.example"
    pre = api.options("/v1/jobs", headers={"Origin": origin, "Access-Control-Request-Method": "POST"})
    assert pre.status_code == 200 and pre.headers["access-control-allow-origin"] == origin
    r = api.post("/v1/jobs", files={"file": ("a.obj", OBJ)}, headers={"Origin": origin})
    exposed = {h.strip().lower() for h in r.headers["access-control-expose-headers"].split(",")}
    assert {"location", "retry-after", "etag"} <= exposed
    assert r.headers["access-control-allow-origin"] == origin and r.headers["location"]
    g = api.get(r.headers["location"], headers={"Origin": origin})
    assert g.headers["access-control-allow-origin"] == origin
    assert {"retry-after", "etag"} <= {
        h.strip().lower() for h in g.headers["access-control-expose-headers"].split(",")}
    assert g.headers["retry-after"] and g.headers["etag"]
    pre_delete = api.options(r.headers["location"], headers={
        "Origin": origin, "Access-Control-Request-Method": "DELETE"})
    assert pre_delete.status_code == 200 and "DELETE" in pre_delete.headers[
        "access-control-allow-methods"]
    other = api.get("/healthz", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in other.headers


def test_health_and_readiness(api: TestClient) -> None:
    assert api.get("/healthz").json()["status"] == "ok"
    ready = api.get("/readyz").json()
    assert ready["status"] == "ready" and set(ready["checks"]) == {"store", "storage", "broker"}


def test_readiness_fails_when_redis_is_unreachable(tmp_path: Path) -> None:
    dead = f"redis://127.0.0.1:{free_port()}/0"
    settings = Settings(**settings_kwargs(tmp_path, dead))
    with TestClient(create_app(settings)) as client:
        r = client.get("/readyz")
        assert client.get("/healthz").status_code == 200  # alive, just not ready
    assert r.status_code == 503 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert r.headers["retry-after"]
    body = r.json()
    assert body["type"] == problem_type("not-ready") and body["status"] == 503
    assert body["checks"]["storage"] == "ok"
    assert body["checks"]["broker"] != "ok" and body["checks"]["store"] != "ok"


def test_failed_record_write_leaves_no_input_behind(api: TestClient, api_settings: Settings,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    store = api.app.state.store  # type: ignore[attr-defined]

    def unreachable(job: JobRecord) -> None:
        raise ConnectionError("job store down")

    monkeypatch.setattr(store, "create", unreachable)
    r = submit(api, OBJ)
    assert r.status_code == 503 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert r.json()["type"] == problem_type("store-unavailable") and r.headers["retry-after"]
    assert "location" not in r.headers
    assert list(api_settings.storage_dir.iterdir()) == []  # the saved input was removed
    monkeypatch.undo()
    ok = submit(api, OBJ)
    assert ok.status_code == 202
    assert [p.name for p in api_settings.storage_dir.iterdir()] == [ok.json()["id"]]


def _record(status: str = "queued", expires_at: float | None = None) -> JobRecord:
    now = time.time()
    return JobRecord(id=new_job_id(now), status=status, filename="a.obj", file_type="obj",
                     size=1, options={}, created_at=now, expires_at=expires_at)


def _walk(api: TestClient, **params: object) -> list[str]:
    """Ids of every page of GET /v1/jobs, following next_cursor."""
    seen: list[str] = []
    cursor = None
    while True:
        query = {**params, **({"cursor": cursor} if cursor else {})}
        body = api.get("/v1/jobs", params=query).json()
        seen += [j["id"] for j in body["items"]]
        cursor = body["next_cursor"]
        if not cursor:
            return seen


def test_listing_walks_past_expired_jobs(api: TestClient) -> None:
    store = api.app.state.store  # type: ignore[attr-defined]
    jobs = [_record() for _ in range(6)]
    jobs[3] = _record("succeeded", expires_at=time.time() - 1)  # expired, not yet swept
    for j in jobs:
        store.create(j)
    ids = sorted((j.id for j in jobs), reverse=True)
    expired = jobs[3].id
    assert _walk(api, limit=2) == [i for i in ids if i != expired]


@pytest.mark.parametrize("status", [None, "canceled"])
def test_listing_pages_have_no_duplicates_or_skips_under_concurrent_submits(
        api: TestClient, status: str | None) -> None:
    store = api.app.state.store  # type: ignore[attr-defined]
    existing = [_record("canceled" if i % 2 else "queued") for i in range(23)]
    for j in existing:
        store.create(j)
    wanted = {j.id for j in existing if status is None or j.status == status}
    stop, inserted = threading.Event(), []

    def insert() -> None:
        while not stop.is_set():
            j = _record("canceled" if len(inserted) % 2 else "queued")
            store.create(j)
            inserted.append(j.id)
            time.sleep(0.001)

    thread = threading.Thread(target=insert)
    thread.start()
    try:
        seen = _walk(api, limit=3, **({"status": status} if status else {}))
    finally:
        stop.set()
        thread.join()
    assert inserted and len(seen) == len(set(seen)) and seen == sorted(seen, reverse=True)
    assert wanted <= set(seen) and set(seen) - wanted <= set(inserted)


UNKNOWN = "0" * 32


@pytest.mark.parametrize("method, path", [
    ("GET", f"/v1/jobs/{UNKNOWN}"), ("DELETE", f"/v1/jobs/{UNKNOWN}"),
    ("GET", f"/v1/jobs/{UNKNOWN}/artifacts/rigged.glb"),
    ("GET", f"/v1/jobs/{UNKNOWN}/artifacts/timings.json"),
    ("GET", "/v1/jobs/not-an-id"), ("DELETE", "/v1/jobs/not-an-id"),
    ("GET", "/v1/jobs/not-an-id/artifacts/ragdoll.json"),
])
def test_unknown_job_is_404_problem_on_every_route(api: TestClient, method: str,
                                                   path: str) -> None:
    r = api.request(method, path)
    assert r.status_code == 404 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert r.json()["type"] == problem_type("not-found") and r.json()["status"] == 404


@pytest.mark.parametrize("header, size, expected", [
    ("bytes=0-9", 100, (0, 9)), ("bytes=90-", 100, (90, 99)), ("bytes=-10", 100, (90, 99)),
    ("bytes=50-500", 100, (50, 99)), ("bytes=-500", 100, (0, 99)), (None, 100, None),
    ("bytes=0-1,5-6", 100, None), ("items=0-1", 100, None), ("bytes=9-3", 100, None),
])
def test_parse_range(header: str | None, size: int, expected: tuple[int, int] | None) -> None:
    assert parse_range(header, size) == expected


@pytest.mark.parametrize("header", ["bytes=100-", "bytes=500-600", "bytes=-0"])
def test_unsatisfiable_range_is_416(header: str) -> None:
    with pytest.raises(ProblemError) as info:
        parse_range(header, 100)
    assert info.value.document["status"] == 416
    assert info.value.headers["Content-Range"] == "bytes */100"


def test_openapi_spec_matches_committed_file() -> None:
    """Regenerate with ``python -m autoragdoll.service.openapi_dump`` when the API changes on purpose."""
    assert SPEC_PATH.is_file(), "openapi/openapi.json missing: run python -m autoragdoll.service.openapi_dump"
    assert render(current_spec()) == SPEC_PATH.read_text(), (
        "openapi/openapi.json is stale: run python -m autoragdoll.service.openapi_dump")


@pytest.mark.parametrize("name", ["a\x00.obj", "a\n.obj", "..", ".", "", "x/y.obj", "C:\\x.obj",
                                  "a" * 300 + ".obj"])
def test_filenames_with_path_parts_or_control_characters_are_refused(name: str) -> None:
    from autoragdoll.service.validation import InvalidUpload, check_filename

    with pytest.raises(InvalidUpload):
        check_filename(name)
    assert check_filename("my model (v2).final.obj") == "my model (v2).final.obj"


def test_glb_header_declared_length_is_checked() -> None:
    from autoragdoll.pipeline.errors import UnreadableMesh
    from autoragdoll.service.validation import check_gltf_header

    glb = _glb()
    padded = glb + b"\x00" * 4
    with pytest.raises(UnreadableMesh, match="declares"):
        check_gltf_header(padded, "glb")
    assert struct.unpack_from("<I", glb, 8)[0] == len(glb)
    check_gltf_header(glb, "glb")
