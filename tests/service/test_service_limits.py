"""Limits that answer instead of falling over: upload size (refused before it is buffered
whole, declared or streamed), the upload deadline (a trickling client holds nothing), the
per-key request rate, the per-tenant and global queue caps, and a burst of 200 submissions
from 20 clients against a real deployment."""

from __future__ import annotations

import collections
import re
import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from service_stack import (
    FINAL,
    ApiServer,
    Deployment,
    Worker,
    delete_prefix,
    settings_kwargs,
    wait_for,
)

from autoragdoll.service.app import create_app
from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem_type
from autoragdoll.service.settings import Settings
from autoragdoll.service.tenants import new_key, open_access_store

SEND_CHUNK = 64 * 1024
GIVE_UP_FACTOR = 8  # stream up to this many times the limit before calling it a failure


def _head(dep: Deployment, extra: str) -> bytes:
    boundary = "xbound"
    return (f"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\n{extra}\r\n").encode()


def _read_rest(sock: socket.socket, data: bytes) -> bytes:
    """Read on from `data` until the headers and the Content-Length body have arrived."""
    sock.settimeout(10)
    while True:
        head, sep, body = data.partition(b"\r\n\r\n")
        if sep:
            m = re.search(rb"(?im)^content-length:\s*(\d+)", head)
            if m is None or len(body) >= int(m.group(1)):
                return data
        try:
            chunk = sock.recv(65536)
        except OSError:
            return data
        if not chunk:
            return data
        data += chunk


def _read_status(sock: socket.socket) -> tuple[int, bytes]:
    data = _read_rest(sock, b"")
    return int(data.split(b" ", 2)[1]), data


def test_declared_oversized_body_is_413_without_sending_it(deployment: Deployment) -> None:
    dep = deployment
    with socket.create_connection(("127.0.0.1", dep.api.port)) as sock:
        sock.sendall(_head(dep, "Content-Length: 10000000000\r\n"))  # 10 GB promised, none sent
        status, raw = _read_status(sock)
    assert status == 413 and b"application/problem+json" in raw
    assert dep.http.get("/healthz").status_code == 200


def test_streamed_oversized_body_is_cut_off_near_the_limit(deployment: Deployment) -> None:
    dep = deployment
    limit = dep.settings.max_body_bytes
    sent = 0
    with socket.create_connection(("127.0.0.1", dep.api.port)) as sock:
        sock.sendall(_head(dep, "Transfer-Encoding: chunked\r\n"))
        part = (b"--xbound\r\nContent-Disposition: form-data; name=\"file\"; filename=\"a.obj\"\r\n"
                b"\r\n")
        sock.sendall(b"%x\r\n%s\r\n" % (len(part), part))
        payload = b"v 0 0 0\n" * (SEND_CHUNK // 8)
        sock.settimeout(5)
        try:
            # stop once the server has answered: its 413 is then in our receive buffer
            while sent < GIVE_UP_FACTOR * limit and not select.select([sock], [], [], 0)[0]:
                sock.sendall(b"%x\r\n%s\r\n" % (len(payload), payload))
                sent += len(payload)
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass  # the server stopped reading and closed: its answer was sent before
        try:
            status, raw = _read_status(sock)  # data received before a reset is still read
        except ConnectionResetError:
            raise AssertionError(f"the server reset the connection after {sent} bytes "
                                 "without a readable answer") from None
    assert sent < GIVE_UP_FACTOR * limit, "server kept reading an unbounded upload"
    assert status == 413, raw
    time.sleep(0.1)
    assert dep.http.get("/healthz").status_code == 200


TETRA = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
BURST_CLIENTS, BURST_PER_CLIENT, BURST_SECONDS = 20, 10, 10.0


def _keys(settings: Settings, *tenants: str, admin: bool = False) -> list[dict[str, str]]:
    out = []
    for tenant in tenants:
        plaintext, record = new_key(tenant, admin=admin)
        open_access_store(settings).add_key(record)
        out.append({"Authorization": f"Bearer {plaintext}"})
    return out


def _post(client: Any, headers: dict[str, str], data: bytes = TETRA) -> Any:
    return client.post("/v1/jobs", files={"file": ("t.obj", data)}, headers=headers)


def _is_problem(r: Any, code: str) -> bool:
    return (r.headers["content-type"] == PROBLEM_MEDIA_TYPE and r.json()["type"] == problem_type(code)
            and int(r.headers["retry-after"]) >= 1)


def test_per_key_rate_answers_429_with_retry_after(tmp_path: Path) -> None:
    settings = Settings(**settings_kwargs(tmp_path / "data", None, rate_limit_per_s=2.0,
                                          rate_limit_burst=4))
    a, b = _keys(settings, "a", "b")
    with TestClient(create_app(settings)) as client:
        answers = [client.get("/v1/jobs", headers=a).status_code for _ in range(6)]
        assert answers[:4] == [200] * 4 and 429 in answers[4:]
        r = client.get("/v1/jobs", headers=a)
        assert r.status_code == 429 and _is_problem(r, "rate-limited")
        assert client.get("/v1/jobs", headers=b).status_code == 200  # per key
        time.sleep(float(r.headers["retry-after"]))
        assert client.get("/v1/jobs", headers=a).status_code == 200  # refilled


def test_tenant_cap_is_429_and_queue_cap_is_503(tmp_path: Path) -> None:
    settings = Settings(**settings_kwargs(tmp_path / "data", None, max_active_jobs_per_tenant=2,
                                          max_queue_depth=3))
    a, b = _keys(settings, "a", "b")
    with TestClient(create_app(settings)) as client:  # no worker: every job stays queued
        assert [_post(client, a).status_code for _ in range(2)] == [202, 202]
        full = _post(client, a)
        assert full.status_code == 429 and _is_problem(full, "too-many-active-jobs")
        assert _post(client, b).status_code == 202  # another tenant has its own cap
        depth = _post(client, b)
        assert depth.status_code == 503 and _is_problem(depth, "queue-full")
        job_id = client.get("/v1/jobs", headers=a).json()["items"][0]["id"]
        assert client.delete(f"/v1/jobs/{job_id}", headers=a).status_code == 200  # cancel
        assert _post(client, a).status_code == 202  # room again


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory, redis_url: str) -> Iterator[dict[str, Any]]:
    """A real deployment with small limits and three keys (tenants a, b; an admin)."""
    root = tmp_path_factory.mktemp("limited")
    kwargs = settings_kwargs(root / "data", redis_url, rate_limit_per_s=5.0, rate_limit_burst=10,
                             max_active_jobs_per_tenant=5, max_queue_depth=8,
                             upload_deadline_s=2.0, limit_retry_after_s=1)
    settings = Settings(**kwargs)
    a, b = _keys(settings, "a", "b")
    (admin,) = _keys(settings, "ops", admin=True)
    worker = Worker(kwargs, root / "worker.log").launch()  # starts while the API does
    api = ApiServer(kwargs, root / "api.log").start()
    worker.wait_ready()
    try:
        yield {"api": api, "a": a, "b": b, "admin": admin, "settings": settings}
    finally:
        api.stop(graceful=False)
        worker.stop(graceful=False)
        delete_prefix(redis_url, kwargs["key_prefix"])


def test_slow_upload_meets_the_deadline_and_holds_no_one(limited: dict[str, Any]) -> None:
    api, deadline = limited["api"], limited["settings"].upload_deadline_s
    auth = limited["a"]["Authorization"]
    started = time.monotonic()
    with socket.create_connection(("127.0.0.1", api.port)) as sock:
        sock.sendall(f"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nAuthorization: {auth}\r\n"
                     "Content-Type: multipart/form-data; boundary=xb\r\n"
                     "Content-Length: 100000\r\n\r\n".encode())
        sock.sendall(b"--xb\r\n")
        with httpx.Client(base_url=api.url, timeout=5, headers=limited["b"]) as other:
            t0 = time.monotonic()
            assert other.get("/healthz").status_code == 200
            assert other.get("/v1/jobs").status_code == 200
            assert time.monotonic() - t0 < deadline  # the trickle blocks nobody
        sock.settimeout(1.0)
        status, raw = None, b""
        while time.monotonic() - started < deadline + 8 and status is None:
            try:
                sock.sendall(b"v")  # 1 byte per second
            except OSError:
                break
            try:
                raw += sock.recv(65536)
                if b"\r\n\r\n" in raw:
                    status = int(raw.split(b" ", 2)[1])
                    raw = _read_rest(sock, raw)
            except TimeoutError:
                pass
        if status is None:
            sock.settimeout(3)
            status, raw = _read_status(sock)
    elapsed = time.monotonic() - started
    assert status == 408 and b"upload-timeout" in raw, raw
    assert deadline - 0.5 <= elapsed <= deadline + 6.0  # slack for a loaded machine


def test_burst_of_200_from_20_clients_gets_only_202_429_503(limited: dict[str, Any]) -> None:
    """20 clients (10 per tenant) each submit 10 jobs spread over 10 s: only 202, 429 and 503
    come back (never a 5xx or a timeout), and every accepted job reaches a final state."""
    api = limited["api"]
    statuses: collections.Counter[int] = collections.Counter()
    codes: collections.Counter[str] = collections.Counter()
    accepted: list[str] = []
    errors: list[str] = []
    lock = threading.Lock()

    def client(n: int) -> None:
        headers = limited["a"] if n % 2 else limited["b"]
        with httpx.Client(base_url=api.url, timeout=30, headers=headers) as http:
            for i in range(BURST_PER_CLIENT):
                time.sleep(max(0.0, start + (i + n / BURST_CLIENTS) * BURST_SECONDS
                               / BURST_PER_CLIENT - time.monotonic()))
                try:
                    r = _post(http, headers)
                except httpx.HTTPError as exc:
                    with lock:
                        errors.append(f"{type(exc).__name__}: {exc}")
                    continue
                with lock:
                    statuses[r.status_code] += 1
                    if r.status_code == 202:
                        accepted.append(r.json()["id"])
                    elif r.headers.get("content-type") == PROBLEM_MEDIA_TYPE:
                        codes[r.json()["type"].rsplit(":", 1)[1]] += 1
                        assert int(r.headers["retry-after"]) >= 1

    start = time.monotonic()
    threads = [threading.Thread(target=client, args=(n,)) for n in range(BURST_CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    took = time.monotonic() - start
    print(f"burst: {dict(statuses)} refusals {dict(codes)} in {took:.1f} s")
    assert not errors, errors[:3]
    assert sum(statuses.values()) == BURST_CLIENTS * BURST_PER_CLIENT
    assert set(statuses) <= {202, 429, 503}, statuses
    assert statuses[202] > 0 and statuses[429] > 0
    with httpx.Client(base_url=api.url, timeout=30, headers=limited["admin"]) as admin:
        def all_final() -> bool:
            page = admin.get("/v1/jobs", params={"limit": 1000})
            if page.status_code != 200:
                return False
            final = {j["id"] for j in page.json()["items"] if j["status"] in FINAL}
            return set(accepted) <= final

        wait_for(all_final, 180, interval=0.5, what="every accepted job to finish")
        jobs = admin.get("/v1/jobs", params={"limit": 1000}).json()["items"]
    mine = [j for j in jobs if j["id"] in set(accepted)]
    assert len(mine) == len(accepted) and all(j["status"] == "succeeded" for j in mine)
