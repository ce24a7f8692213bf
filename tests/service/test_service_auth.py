"""API keys and tenants in-process (embedded store, no worker): open mode, Bearer auth,
tenant isolation on every path of the committed OpenAPI document, admin keys, the refusal
to start unprotected, the ``keys`` CLI, idempotent submission and the audit log."""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_stack import sample_bytes, settings_kwargs, submit

from autoragdoll.service.api.auth import KEY_CACHE_S
from autoragdoll.service.app import create_app
from autoragdoll.service.cli import main as cli_main
from autoragdoll.service.jobstore import RUNNING, SUCCEEDED, UNFINISHED, open_store
from autoragdoll.service.openapi_dump import SPEC_PATH
from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem_type
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import open_storage
from autoragdoll.service.tenants import new_key, open_access_store

OBJ = sample_bytes("humanoid", segments=8)
ARTIFACT = b'{"fake": "artifact written by the test as a worker would"}'


def _settings(tmp_path: Path, **overrides: Any) -> Settings:
    return Settings(**settings_kwargs(tmp_path / "data", None, **overrides))


def _key(settings: Settings, tenant: str, *, admin: bool = False) -> tuple[str, str]:
    """(plaintext key, key id) of a new key stored for ``tenant``."""
    plaintext, record = new_key(tenant, admin=admin)
    open_access_store(settings).add_key(record)
    return plaintext, record.id


def _bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture()
def tenants(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """An app with keys for tenants a and b and an admin key (auth is on)."""
    settings = _settings(tmp_path)
    keys = {"a": _key(settings, "a"), "b": _key(settings, "b"),
            "admin": _key(settings, "ops", admin=True)}
    with TestClient(create_app(settings)) as client:
        yield {"client": client, "settings": settings,
               "h": {name: _bearer(k) for name, (k, _) in keys.items()},
               "ids": {name: kid for name, (_, kid) in keys.items()}}


def test_open_mode_on_loopback_without_keys(api: TestClient) -> None:
    r = submit(api, OBJ)
    assert r.status_code == 202 and r.json()["tenant"] == ""
    assert api.get("/v1/jobs").json()["items"][0]["id"] == r.json()["id"]


def test_a_key_ends_open_mode_and_bad_keys_are_401(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    with TestClient(create_app(settings)) as client:
        assert client.get("/v1/jobs").status_code == 200  # open
        key, key_id = _key(settings, "acme")
        time.sleep(KEY_CACHE_S)
        for headers in ({}, _bearer("ard_000000000000_nope"), {"Authorization": "Basic eDp5"},
                        _bearer(key[:-1] + "x"), _bearer("garbage")):
            r = client.get("/v1/jobs", headers=headers)
            assert r.status_code == 401, headers
            assert r.headers["content-type"] == PROBLEM_MEDIA_TYPE
            assert r.json()["type"] == problem_type("unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer")
        assert client.get("/v1/jobs", headers=_bearer(key)).status_code == 200
        assert client.get("/healthz").status_code == 200  # health stays public
        assert client.get("/openapi.json").status_code == 200
        open_access_store(settings).revoke_key(key_id, time.time())
        time.sleep(KEY_CACHE_S)
        assert client.get("/v1/jobs", headers=_bearer(key)).status_code == 401


def test_unprotected_non_loopback_bind_refuses_to_start(tmp_path: Path) -> None:
    settings = _settings(tmp_path, host="0.0.0.0")
    with pytest.raises(SystemExit, match="refusing to start.*no API key.*keys create"):
        create_app(settings)
    with pytest.raises(SystemExit, match="refusing to start"):
        create_app(_settings(tmp_path, require_keys=True))
    _key(settings, "acme")
    assert create_app(settings) is not None  # with a key it starts


def _succeed(settings: Settings, job_id: str) -> None:
    """Finish a job as the worker would: artifact file plus the succeeded record."""
    store, storage = open_store(settings), open_storage(settings)
    storage.put(job_id, "ragdoll.json", ARTIFACT)
    meta = {"ragdoll.json": {"size": len(ARTIFACT), "sha256": hashlib.sha256(ARTIFACT).hexdigest()}}
    store.update(job_id, expect=UNFINISHED, changes={"status": RUNNING})
    store.update(job_id, expect={RUNNING}, changes={
        "status": SUCCEEDED, "artifacts": meta, "finished_at": time.time(),
        "expires_at": time.time() + 3600})


def _concrete(path: str, params: dict[str, str]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: params.get(m.group(1), "x"), path)


def test_tenant_probe_walks_every_path_of_the_openapi_document(tenants: dict[str, Any]) -> None:
    """Tenant b's key gets 404 for tenant a's jobs on every operation that names a job, and
    a's job is untouched afterwards; the admin key sees it."""
    client, h, settings = tenants["client"], tenants["h"], tenants["settings"]
    done = submit_as(client, h["a"]).json()["id"]
    _succeed(settings, done)
    pending = submit_as(client, h["a"]).json()["id"]
    spec = json.loads(SPEC_PATH.read_text())
    probed = 0
    for path, operations in spec["paths"].items():
        if "{job_id}" not in path:
            continue
        for method in operations:
            for job_id in (done, pending):
                url = _concrete(path, {"job_id": job_id, "name": "ragdoll.json"})
                r = client.request(method.upper(), url, headers=h["b"])
                assert r.status_code == 404, (method, url, r.status_code)
                assert r.json()["type"] == problem_type("not-found")
                assert job_id not in r.text or "no job with id" in r.json()["detail"]
                probed += 1
    assert probed >= 6  # GET job, DELETE job, GET artifact, each on two jobs (+ any others)
    # every parameterless GET under /v1/ (the list, event streams, ...) shows b none of a's
    listed = 0
    for path, operations in spec["paths"].items():
        if not path.startswith("/v1/") or "{" in path or "get" not in operations:
            continue
        names = {p["name"] for p in operations["get"].get("parameters", [])}
        params = {"max_s": "1"} if "max_s" in names else {}
        r = client.get(path, params=params, headers=h["b"])
        assert r.status_code == 200, (path, r.status_code)
        assert done not in r.text and pending not in r.text, path
        listed += 1
    assert listed >= 1
    for job_id in (done, pending):
        assert client.get(f"/v1/jobs/{job_id}", headers=h["a"]).status_code == 200
        assert client.get(f"/v1/jobs/{job_id}", headers=h["admin"]).status_code == 200
    art = client.get(f"/v1/jobs/{done}/artifacts/ragdoll.json", headers=h["a"])
    assert art.status_code == 200 and art.content == ARTIFACT
    assert client.get(f"/v1/jobs/{done}/artifacts/ragdoll.json", headers=h["admin"]).content == ARTIFACT
    # the list (every status filter): b sees none of a's jobs; a sees both; admin sees all
    mine = submit_as(client, h["b"]).json()["id"]
    for status in (None, "queued", "succeeded"):
        params = {"status": status} if status else {}
        seen_b = {j["id"] for j in client.get("/v1/jobs", params=params, headers=h["b"]).json()["items"]}
        seen_a = {j["id"] for j in client.get("/v1/jobs", params=params, headers=h["a"]).json()["items"]}
        assert not seen_b & {done, pending} and not seen_a & {mine}
    everyone = {j["id"] for j in client.get("/v1/jobs", headers=h["admin"]).json()["items"]}
    assert everyone == {done, pending, mine}
    assert client.delete(f"/v1/jobs/{pending}", headers=h["admin"]).json()["status"] == "canceled"


def submit_as(client: TestClient, headers: dict[str, str], data: bytes = OBJ,
              **form: str) -> Any:
    return client.post("/v1/jobs", files={"file": ("figure.obj", data)}, data=form,
                       headers=headers)


def test_idempotent_submission(tenants: dict[str, Any]) -> None:
    client, h = tenants["client"], tenants["h"]
    key = {"Idempotency-Key": "batch-7/file-1"}
    first = submit_as(client, {**h["a"], **key})
    assert first.status_code == 202
    again = submit_as(client, {**h["a"], **key})
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    assert len(client.get("/v1/jobs", headers=h["a"]).json()["items"]) == 1  # no second job
    changed = submit_as(client, {**h["a"], **key}, options='{"shape": "box"}')
    assert changed.status_code == 422
    assert changed.json()["type"] == problem_type("idempotency-key-mismatch")
    other_file = submit_as(client, {**h["a"], **key}, data=sample_bytes("quadruped", segments=8))
    assert other_file.status_code == 422
    # keys are per tenant: b's identical key is a new job of b's
    theirs = submit_as(client, {**h["b"], **key})
    assert theirs.status_code == 202 and theirs.json()["id"] != first.json()["id"]
    bad = submit_as(client, {**h["a"], "Idempotency-Key": "x" * 256})
    assert bad.status_code == 422
    # a deleted job frees its key
    job_id = first.json()["id"]
    client.delete(f"/v1/jobs/{job_id}", headers=h["a"])  # cancel
    client.delete(f"/v1/jobs/{job_id}", headers=h["a"])  # delete
    fresh = submit_as(client, {**h["a"], **key})
    assert fresh.status_code in (202, 409)  # 409 only within the in-flight window
    if fresh.status_code == 409:
        assert fresh.headers["retry-after"]


def test_audit_log_line_per_state_change(tenants: dict[str, Any],
                                         caplog: pytest.LogCaptureFixture) -> None:
    client, h, ids = tenants["client"], tenants["h"], tenants["ids"]
    with caplog.at_level(logging.INFO, logger="autoragdoll.audit"):
        job_id = submit_as(client, h["a"]).json()["id"]
        client.delete(f"/v1/jobs/{job_id}", headers=h["admin"])
        client.delete(f"/v1/jobs/{job_id}", headers=h["a"])
    lines = [json.loads(r.getMessage()) for r in caplog.records if r.name == "autoragdoll.audit"]
    mine = [line for line in lines if line["job"] == job_id]
    assert [(line["from"], line["to"]) for line in mine] == [
        (None, "queued"), ("queued", "canceled"), ("canceled", "deleted")]
    assert [line["key_id"] for line in mine] == [ids["a"], ids["admin"], ids["a"]]
    assert all(line["tenant"] == "a" and line["client"].startswith("testclient") for line in mine)
    secrets_ = [v.split("_", 2)[2] for v in (hv["Authorization"].split()[1] for hv in h.values())]
    assert not any(s in caplog.text for s in secrets_)  # never the key itself


def test_keys_cli_create_list_revoke(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    monkeypatch.setenv("AUTORAGDOLL_DATA_DIR", str(data))
    assert cli_main(["keys", "create", "--tenant", "studio-1", "--label", "render farm"]) == 0
    out = capsys.readouterr().out
    key = re.search(r"ard_\w+_[\w-]+", out).group(0)
    assert "whsec_" in out and "shown only this once" in out
    assert cli_main(["keys", "list", "--json"]) == 0
    listed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(k["tenant"], k["admin"], k["label"]) for k in listed] == [
        ("studio-1", False, "render farm")]
    key_id = listed[0]["id"]
    stored = (data / "jobs.sqlite").read_bytes().decode(errors="replace")
    assert key not in json.dumps(listed) and key.split("_", 2)[2] not in stored  # hashed
    assert cli_main(["keys", "revoke", key_id]) == 0
    assert cli_main(["keys", "list"]) == 0
    assert "studio-1" in capsys.readouterr().out
    assert cli_main(["keys", "revoke", "ffffffffffff"]) == 2
    assert cli_main(["keys", "create", "--tenant", "bad name!"]) == 2
    settings = Settings(data_dir=data)
    assert not open_access_store(settings).has_active_keys()


def test_reflected_ids_are_truncated(api: TestClient) -> None:
    r = api.get("/v1/jobs/" + "a" * 60_000)
    assert r.status_code == 404 and len(r.json()["detail"]) < 200


def test_failed_upload_leaves_no_job_directory(tmp_path: Path) -> None:
    storage = open_storage(_settings(tmp_path))

    class Broken:
        def read(self, *_: Any) -> bytes:
            raise OSError(28, "No space left on device")

    job_id = "0" * 32
    with pytest.raises(OSError):
        storage.put_file(job_id, "input.obj", Broken())  # type: ignore[arg-type]
    assert not (tmp_path / "data" / "jobs" / job_id).exists()


def test_non_pipeline_failures_name_a_real_stage() -> None:
    from autoragdoll.service.problems import SERVICE_STAGE, error_record, service_error

    assert error_record(RuntimeError("boom"), stage="load-input")["stage"] == "load-input"
    assert error_record(RuntimeError("boom"))["stage"] == SERVICE_STAGE != "unknown"
    assert service_error("queue-unavailable", "down", stage="enqueue")["stage"] == "enqueue"


def test_openapi_findings_are_fixed(api: TestClient) -> None:
    """What schemathesis found on the old document: empty cursor, options "null", the Allow
    header of a 405, and undocumented 413/500 answers."""
    assert api.get("/v1/jobs", params={"cursor": ""}).status_code == 200
    r = api.post("/v1/jobs", files={"file": ("a.obj", OBJ)}, data={"options": "null"})
    assert r.status_code == 202 and r.json()["options"]["shape"]
    job_id = r.json()["id"]
    r = api.put(f"/v1/jobs/{job_id}")
    assert r.status_code == 405
    assert {m.strip() for m in r.headers["allow"].split(",")} >= {"GET", "DELETE", "HEAD"}
    assert "POST" in api.put("/v1/jobs").headers["allow"]
    spec = json.loads(SPEC_PATH.read_text())
    art = spec["paths"]["/v1/jobs/{job_id}/artifacts/{name}"]["get"]["responses"]
    assert {"413", "500", "401", "429"} <= set(art)
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"


def test_serve_on_a_public_address_without_keys_exits_with_the_reason(tmp_path: Path) -> None:
    import subprocess
    import sys

    from service_stack import code_snapshot, env_of

    done = subprocess.run(
        [sys.executable, "-m", "autoragdoll.service.serve", "serve", "--host", "0.0.0.0",
         "--port", "0", "--data-dir", str(tmp_path / "data")],
        cwd=code_snapshot(), env=env_of({}), capture_output=True, text=True, timeout=60)
    assert done.returncode != 0
    assert "refusing to start" in done.stderr and "keys create" in done.stderr
    assert "0.0.0.0" in done.stderr


def test_open_mode_never_serves_a_request_that_came_in_on_a_public_address() -> None:
    from autoragdoll.service.api.auth import reached_on_loopback

    assert reached_on_loopback({"server": ("127.0.0.1", 8000)})
    assert reached_on_loopback({"server": ("::1", 8000)})
    assert reached_on_loopback({"server": None})  # unix socket
    assert reached_on_loopback({"server": ("testserver", 80)})  # in-process client
    assert not reached_on_loopback({"server": ("10.0.0.5", 8000)})
    assert not reached_on_loopback({"server": ("0.0.0.0", 8000)})
