"""Webhooks against a real deployment (Redis, Celery worker, uvicorn) and a receiver on
loopback: one verified delivery per final state, retries with backoff after a failed
delivery, attempts recorded on the job, SSRF refusals, and the bulk client's
Idempotency-Key."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_stack import (
    FINAL,
    ApiServer,
    Worker,
    delete_prefix,
    sample_bytes,
    settings_kwargs,
    wait_for,
    wait_status,
)
from standardwebhooks.webhooks import Webhook

from autoragdoll.service import webhooks
from autoragdoll.service.client import run_bulk
from autoragdoll.service.jobstore import JobRecord
from autoragdoll.service.settings import Settings
from autoragdoll.service.tenants import new_key, open_access_store

OBJ = sample_bytes("humanoid", segments=8)
JUNK = b"\x00\x01 not a mesh " * 50


class Receiver:
    """An HTTP server on 127.0.0.1 recording every request; ``/flaky/...`` answers 500 to
    the first delivery of each webhook-id, ``/down/...`` always 503, anything else 204."""

    def __init__(self) -> None:
        self.requests: list[dict[str, Any]] = []
        self.lock = threading.Lock()
        seen: set[tuple[str, str]] = set()
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers.get("content-length", 0)))
                headers = {k.lower(): v for k, v in self.headers.items()}
                with owner.lock:
                    owner.requests.append({"path": self.path, "headers": headers, "body": body,
                                           "at": time.time()})
                    first = (self.path, headers.get("webhook-id", "")) not in seen
                    seen.add((self.path, headers.get("webhook-id", "")))
                if self.path.startswith("/down") or (self.path.startswith("/flaky") and first):
                    self.send_response(503 if self.path.startswith("/down") else 500)
                else:
                    self.send_response(204)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def at(self, path: str) -> list[dict[str, Any]]:
        with self.lock:
            return [r for r in self.requests if r["path"] == path]


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, redis_url: str) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("webhooks")
    kwargs = settings_kwargs(root / "data", redis_url, webhook_allow_private=True,
                             webhook_backoff_s=0.5, webhook_max_attempts=3, webhook_timeout_s=5)
    settings = Settings(**kwargs)
    access = open_access_store(settings)
    plaintext, key = new_key("studio")
    access.add_key(key)
    worker = Worker(kwargs, root / "worker.log").launch()  # starts while the API does
    api = ApiServer(kwargs, root / "api.log").start()
    worker.wait_ready()
    receiver = Receiver()
    http = httpx.Client(base_url=api.url, timeout=60,
                        headers={"Authorization": f"Bearer {plaintext}"})
    try:
        yield {"http": http, "api": api, "worker": worker, "receiver": receiver, "key": plaintext,
               "secret": access.ensure_tenant("studio").webhook_secret, "access": access,
               "settings": settings}
    finally:
        http.close()
        receiver.server.shutdown()
        api.stop(graceful=False)
        worker.stop(graceful=False)
        delete_prefix(redis_url, kwargs["key_prefix"])


def _submit(http: httpx.Client, data: bytes, callback: str, name: str = "figure.obj") -> str:
    r = http.post("/v1/jobs", files={"file": (name, data)}, data={"callback_url": callback})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _verified(secret: str, request: dict[str, Any]) -> dict[str, Any]:
    return Webhook(secret).verify(request["body"], request["headers"])


def test_one_verified_delivery_per_final_state(stack: dict[str, Any]) -> None:
    http, rx, secret = stack["http"], stack["receiver"], stack["secret"]
    ok = _submit(http, OBJ, rx.url("/ok/succeeded"))
    bad = _submit(http, JUNK, rx.url("/ok/failed"))
    slow = _submit(http, OBJ, rx.url("/ok/canceled"))
    assert http.delete(f"/v1/jobs/{slow}").status_code in (200, 204)
    for job_id in (ok, bad):
        wait_status(http, job_id, FINAL)
    for path, job_id, status in (("/ok/succeeded", ok, "succeeded"), ("/ok/failed", bad, "failed"),
                                 ("/ok/canceled", slow, "canceled")):
        got = wait_for(lambda p=path: rx.at(p), 60, what=f"a delivery to {path}")
        event = _verified(secret, got[0])
        assert event["type"] == f"job.{status}" and event["data"]["id"] == job_id
        assert event["data"]["status"] == status
        assert got[0]["headers"]["webhook-id"] == f"msg_{job_id}_{status}"
        assert abs(int(got[0]["headers"]["webhook-timestamp"]) - time.time()) < 120
    time.sleep(2.0)  # nothing more arrives: exactly one delivery each
    for path in ("/ok/succeeded", "/ok/failed", "/ok/canceled"):
        assert len(rx.at(path)) == 1, path
    job = http.get(f"/v1/jobs/{ok}").json()
    assert [(d["attempt"], d["delivered"], d["status_code"]) for d in job["webhook_deliveries"]] == [
        (1, True, 204)]
    # the worker's audit lines: running and succeeded, with the submitter's key id
    key_id = stack["key"].split("_")[1]
    audit = [json.loads(line[line.index("{"):]) for line in stack["worker"].log().splitlines()
             if '"audit": "job.state"' in line]
    assert [(a["from"], a["to"]) for a in audit if a["job"] == ok] == [
        ("queued", "running"), ("running", "succeeded")]
    assert all(a["key_id"] == key_id and a["tenant"] == "studio" for a in audit if a["job"] == ok)
    forged = dict(rx.at("/ok/succeeded")[0], body=rx.at("/ok/succeeded")[0]["body"] + b" ")
    with pytest.raises(Exception, match="signature"):
        _verified(secret, forged)


def test_failed_delivery_is_retried_with_backoff(stack: dict[str, Any]) -> None:
    http, rx, secret = stack["http"], stack["receiver"], stack["secret"]
    flaky = _submit(http, OBJ, rx.url("/flaky/1"))
    down = _submit(http, OBJ, rx.url("/down/1"))
    got = wait_for(lambda: len(rx.at("/flaky/1")) >= 2 and rx.at("/flaky/1"), 90,
                   what="the retried delivery")
    assert [_verified(secret, r)["data"]["id"] for r in got] == [flaky, flaky]
    assert got[0]["headers"]["webhook-id"] == got[1]["headers"]["webhook-id"]
    assert got[1]["at"] - got[0]["at"] >= 0.4  # backoff (0.5 s base)

    def recorded(job_id: str, n: int) -> list[dict[str, Any]] | None:
        ds = http.get(f"/v1/jobs/{job_id}").json()["webhook_deliveries"]
        return ds if len(ds) >= n else None

    attempts = wait_for(lambda: recorded(flaky, 2), 30, what="two recorded attempts")
    assert [(d["attempt"], d["status_code"], d["delivered"]) for d in attempts] == [
        (1, 500, False), (2, 204, True)]
    # always failing: 3 attempts (the setting), with doubling gaps, then given up
    given_up = wait_for(lambda: recorded(down, 3), 90, what="three attempts")
    time.sleep(2.5)
    assert len(rx.at("/down/1")) == 3 and len(recorded(down, 3) or []) == 3
    gaps = [b["at"] - a["at"] for a, b in zip(rx.at("/down/1"), rx.at("/down/1")[1:], strict=False)]
    assert gaps[1] > gaps[0] * 1.5
    assert all(not d["delivered"] and d["error"] for d in given_up)


def test_tenant_webhook_url_gets_every_job(stack: dict[str, Any]) -> None:
    http, rx, access = stack["http"], stack["receiver"], stack["access"]
    access.set_webhook_url("studio", rx.url("/tenant"))
    try:
        job_id = _submit(http, OBJ, rx.url("/ok/own"))
        wait_status(http, job_id, FINAL)
        wait_for(lambda: rx.at("/tenant") and rx.at("/ok/own"), 60, what="both deliveries")
        assert _verified(stack["secret"], rx.at("/tenant")[0])["data"]["id"] == job_id
    finally:
        access.set_webhook_url("studio", None)


def test_callback_ssrf_is_refused_unless_allowed(tmp_path: Path) -> None:
    for url in ("http://127.0.0.1:9/x", "http://10.1.2.3/x", "http://169.254.169.254/latest",
                "http://[::1]/x", "http://localhost/x", "http://[::ffff:127.0.0.1]/x",
                "ftp://example.com/x", "http:///x", "http://0.0.0.0/"):
        with pytest.raises(webhooks.UnsafeTarget):
            webhooks.resolve(url, allow_private=False)
    assert webhooks.resolve("http://127.0.0.1:9/x", allow_private=True) == "127.0.0.1"
    # a name is checked on what it resolves to, at delivery time
    host = socket.gethostname()
    try:
        resolved = socket.gethostbyname(host)
    except OSError:
        resolved = ""
    if resolved:
        with pytest.raises(webhooks.UnsafeTarget, match="resolves to"):
            webhooks.resolve(f"http://{host}:9/x", allow_private=False)
    settings = Settings(data_dir=tmp_path, webhook_allow_private=False)
    job = JobRecord(id="0" * 32, status="succeeded", filename="a.obj", file_type="obj", size=1,
                    options={}, created_at=time.time(), callback_url="http://127.0.0.1:9/x")
    status, error = webhooks.post(job.callback_url or "", b"{}", {}, settings=settings)
    assert status is None and error and error.startswith("refused")


def test_callback_url_is_validated_at_submission(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from autoragdoll.service.app import create_app

    settings = Settings(**settings_kwargs(tmp_path / "data", None))
    with TestClient(create_app(settings)) as client:
        for url in ("http://127.0.0.1:8000/hook", "http://192.168.1.1/", "not a url",
                    "javascript:alert(1)"):
            r = client.post("/v1/jobs", files={"file": ("a.obj", OBJ)}, data={"callback_url": url})
            assert r.status_code == 422, url
        r = client.post("/v1/jobs", files={"file": ("a.obj", OBJ)},
                        data={"callback_url": "https://hooks.example.com/autoragdoll?x=1"})
        assert r.status_code == 202 and r.json()["callback_url"].startswith("https://hooks.")


def test_bulk_client_rerun_after_lost_manifest_creates_no_second_job(
        stack: dict[str, Any], tmp_path: Path) -> None:
    http = stack["http"]
    files = []
    for i in range(3):
        f = tmp_path / f"m{i}.obj"
        f.write_bytes(sample_bytes("humanoid", segments=6 + i))
        files.append(f)
    before = {j["id"] for j in http.get("/v1/jobs", params={"limit": 1000}).json()["items"]}
    first = run_bulk(files, server=stack["api"].url, out=tmp_path / "out", api_key=stack["key"],
                     stream=open("/dev/null", "w"))  # noqa: SIM115
    assert [o.status for o in first] == ["submitted"] * 3
    (tmp_path / "out" / "manifest.json").unlink()  # the crash lost what the client knew
    second = run_bulk(files, server=stack["api"].url, out=tmp_path / "out", api_key=stack["key"],
                      stream=open("/dev/null", "w"))  # noqa: SIM115
    assert [o.job_id for o in second] == [o.job_id for o in first]
    after = {j["id"] for j in http.get("/v1/jobs", params={"limit": 1000}).json()["items"]}
    assert after - before == {o.job_id for o in first}
    listing = json.dumps(http.get("/v1/jobs", params={"limit": 1000}).json())
    assert stack["key"] not in listing
