"""End to end over HTTP on a real deployment (Redis, Celery prefork worker, uvicorn):
submit -> poll -> download, artifacts byte-identical to a direct pipeline run, and bad
input that only the worker can detect."""

from __future__ import annotations

import errno
import http.server
import json
import os
import threading
from pathlib import Path
from typing import Any

import pytest
from service_stack import FINAL, Deployment, direct_artifacts, sample_bytes, submit, wait_status

from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem_type

ARTIFACTS = {"rigged.glb", "preview.glb", "ragdoll.json", "ragdoll.xml", "skeleton.json", "timings.json",
             "diagnostics.json"}
MEDIA = {"rigged.glb": "model/gltf-binary", "preview.glb": "model/gltf-binary",
         "ragdoll.xml": "application/xml"}
NONDETERMINISTIC = {"timings.json"}  # wall-clock seconds differ run to run


def assert_same_artifacts(downloaded: dict[str, bytes], expected: dict[str, bytes]) -> None:
    """Every artifact byte-identical, except timings.json which must name the same stages."""
    assert set(downloaded) == set(expected)
    for name in expected:
        if name in NONDETERMINISTIC:
            got, want = json.loads(downloaded[name]), json.loads(expected[name])
            assert set(got["stages"]) == set(want["stages"]) and got["total"] > 0
        else:
            assert downloaded[name] == expected[name], f"{name} differs from a direct run"


def download_all(dep: Deployment, job: dict[str, Any]) -> dict[str, bytes]:
    out = {}
    for art in job["artifacts"]:
        r = dep.http.get(art["href"])
        assert r.status_code == 200
        assert r.headers["content-type"].split(";")[0] == MEDIA.get(art["name"], "application/json")
        assert r.headers["etag"] == art["etag"] and int(r.headers["content-length"]) == art["size"]
        out[art["name"]] = r.content
    return out


def test_submit_poll_download_matches_direct_pipeline_run(deployment: Deployment) -> None:
    dep = deployment
    data = sample_bytes("humanoid", segments=12)
    options = {"seed": 7, "shape": "box"}
    r = submit(dep.http, data, "figure.obj", options)
    assert r.status_code == 202, r.text
    etag, job = None, r.json()
    polls = 0
    while job["status"] not in FINAL:
        g = dep.http.get(r.headers["location"], headers={"If-None-Match": etag} if etag else {})
        polls += 1
        assert g.status_code in (200, 304) and polls < 2000
        if g.status_code == 200:
            job, etag = g.json(), g.headers["etag"]
            assert "retry-after" in g.headers or job["status"] in FINAL
    assert job["status"] == "succeeded", job
    final = dep.http.get(r.headers["location"])
    assert final.headers["etag"] and "retry-after" not in final.headers  # nothing to wait for
    assert job["attempts"] == 1 and job["progress"] == 1.0 and job["error"] is None
    assert job["created_at"] <= job["started_at"] <= job["finished_at"] < job["expires_at"]
    assert set(job["timings"]["stages"]) >= {"mesh_loading", "skeleton", "ragdoll", "export"}
    assert {a["name"] for a in job["artifacts"]} == ARTIFACTS
    downloaded = download_all(dep, job)
    assert_same_artifacts(downloaded, direct_artifacts(data, "obj", options))


def test_artifact_etag_and_ranges(deployment: Deployment) -> None:
    dep = deployment
    job = submit(dep.http, sample_bytes("quadruped", segments=10), "dog.obj").json()
    job = wait_status(dep.http, job["id"], FINAL)
    assert job["status"] == "succeeded", job
    href = f"/v1/jobs/{job['id']}/artifacts/rigged.glb"
    full = dep.http.get(href)
    etag, body = full.headers["etag"], full.content
    assert full.headers["accept-ranges"] == "bytes" and body[:4] == b"glTF"
    assert dep.http.get(href, headers={"If-None-Match": etag}).status_code == 304
    part = dep.http.get(href, headers={"Range": "bytes=4-19"})
    assert part.status_code == 206 and part.content == body[4:20]
    assert part.headers["content-range"] == f"bytes 4-19/{len(body)}"
    tail = dep.http.get(href, headers={"Range": "bytes=-7"})
    assert tail.status_code == 206 and tail.content == body[-7:]
    stale = dep.http.get(href, headers={"Range": "bytes=0-3", "If-Range": '"stale"'})
    assert stale.status_code == 200 and stale.content == body
    bad = dep.http.get(href, headers={"Range": f"bytes={len(body)}-"})
    assert bad.status_code == 416 and bad.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert bad.headers["content-range"] == f"bytes */{len(body)}"


def test_delete_of_succeeded_job_removes_record_and_files(deployment: Deployment) -> None:
    dep = deployment
    job = submit(dep.http, sample_bytes("humanoid", segments=6), "gone.obj").json()
    job = wait_status(dep.http, job["id"], FINAL)
    assert job["status"] == "succeeded", job
    job_dir = dep.settings.storage_dir / job["id"]
    assert {p.name for p in job_dir.iterdir()} == ARTIFACTS | {"input.obj"}
    r = dep.http.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 204 and not r.content
    assert not job_dir.exists()
    for path in (f"/v1/jobs/{job['id']}", job["artifacts"][0]["href"]):
        gone = dep.http.get(path)
        assert gone.status_code == 404 and gone.headers["content-type"] == PROBLEM_MEDIA_TYPE
    listed = dep.http.get("/v1/jobs", params={"status": "succeeded", "limit": 1000}).json()
    assert job["id"] not in {j["id"] for j in listed["items"]}
    assert dep.http.delete(f"/v1/jobs/{job['id']}").status_code == 404


def test_nan_vertices_fail_the_job_with_a_typed_error(deployment: Deployment) -> None:
    dep = deployment
    obj = sample_bytes("humanoid", segments=8).replace(b"\nv ", b"\nv nan ", 5)
    r = submit(dep.http, obj, "nan.obj")
    assert r.status_code == 202, r.text  # parse-level defect: found when the worker loads it
    job = wait_status(dep.http, r.json()["id"], FINAL)
    assert job["status"] == "failed" and job["error"]["type"] == problem_type("invalid-geometry")
    assert job["error"]["stage"] == "mesh_loading" and job["error"]["detail"]
    assert job["artifacts"] == []
    a = dep.http.get(f"/v1/jobs/{job['id']}/artifacts/rigged.glb")
    assert a.status_code == 409 and a.headers["content-type"] == PROBLEM_MEDIA_TYPE
    assert a.json()["type"] == problem_type("job-failed")
    assert a.json()["error"]["type"] == problem_type("invalid-geometry")


def _fifo_was_opened(path: Path) -> bool:
    """True if some process holds ``path`` (a FIFO) open for reading."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    except OSError as exc:
        assert exc.errno == errno.ENXIO
        return False
    os.close(fd)
    return True


def test_obj_external_references_are_never_read(deployment: Deployment, tmp_path: Path) -> None:
    """mtllib / map_Kd at /etc/passwd, ../../x and a FIFO: the job reaches a final state
    (a reader would block on the FIFO forever) and nothing outside the upload shows up."""
    dep = deployment
    fifo = tmp_path / "trap.mtl"
    os.mkfifo(fifo)
    base = sample_bytes("humanoid", segments=8)
    for ref in ("/etc/passwd", "../../x", str(fifo), f"file://{fifo}"):
        obj = f"mtllib {ref}\nusemtl skin\nmap_Kd {ref}\n".encode() + base
        r = submit(dep.http, obj, "refs.obj")
        assert r.status_code == 202, r.text
        job = wait_status(dep.http, r.json()["id"], FINAL, timeout=60)
        assert not _fifo_was_opened(fifo)
        if job["status"] == "failed":
            assert job["error"]["type"] == problem_type("external-reference"), job
        else:
            assert job["status"] == "succeeded", job
            for blob in download_all(dep, job).values():
                assert b"root:" not in blob
    assert dep.http.get("/healthz").status_code == 200


class _CountingHandler(http.server.BaseHTTPRequestHandler):
    hits: list[str] = []

    def do_GET(self) -> None:  # noqa: N802 (http.server API)
        self.hits.append(self.path)
        self.send_response(200)
        self.end_headers()
        self.wfile.write(b"\x00" * 64)

    def log_message(self, *args: Any) -> None:
        return


@pytest.fixture()
def http_trap() -> Any:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _CountingHandler)
    _CountingHandler.hits = []
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}", _CountingHandler.hits
    server.shutdown()


def test_gltf_remote_and_file_uris_are_refused_unread(deployment: Deployment, http_trap: Any,
                                                    tmp_path: Path) -> None:
    dep = deployment
    url, hits = http_trap
    fifo = tmp_path / "trap.bin"
    os.mkfifo(fifo)
    for kind, uri in (("buffers", f"{url}/buf.bin"), ("images", f"{url}/tex.png"),
                      ("buffers", f"file://{fifo}"), ("buffers", "../../x.bin")):
        doc: dict[str, Any] = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}]}
        doc[kind] = [{"byteLength": 64, "uri": uri}] if kind == "buffers" else [{"uri": uri}]
        r = submit(dep.http, json.dumps(doc).encode(), "remote.gltf")
        assert r.status_code == 422 and r.headers["content-type"] == PROBLEM_MEDIA_TYPE
        assert r.json()["type"] == problem_type("external-reference")
    assert hits == [] and not _fifo_was_opened(fifo)


def test_readyz_on_real_deployment(deployment: Deployment) -> None:
    r = deployment.http.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"] == {
        "store": "ok", "storage": "ok", "broker": "ok"}
