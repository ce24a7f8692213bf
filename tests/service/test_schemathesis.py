"""Schema-driven fuzzing: schemathesis runs every operation of the committed
openapi/openapi.json against the live app (uvicorn subprocess, embedded mode), with a
bounded number of examples per operation, and must find no 5xx and no answer that
disagrees with the document (status codes, content types, headers, bodies, Allow).

Two of its checks are left out because they judge semantics the document cannot state:
``positive_data_acceptance`` (a schema-valid upload must be a real mesh to be accepted) and
``use_after_free`` (DELETE of an unfinished job cancels it and the job stays readable).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from service_stack import ApiServer, settings_kwargs

from autoragdoll.service.openapi_dump import SPEC_PATH
from autoragdoll.service.settings import Settings
from autoragdoll.service.tenants import new_key, open_access_store

MAX_EXAMPLES = 40
SEED = 20261215
EXCLUDED_CHECKS = "positive_data_acceptance,use_after_free"
RUN_TIMEOUT_S = 300


def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis") or shutil.which("st")
    if exe:
        return [exe]
    return [sys.executable, "-m", "schemathesis.cli"]


@pytest.mark.parametrize("mode", ["keys", "open"])
def test_schemathesis_finds_no_server_error_and_no_spec_violation(tmp_path: Path,
                                                                  mode: str) -> None:
    kwargs = settings_kwargs(tmp_path / "data", None, max_upload_bytes=200_000,
                             rate_limit_per_s=1000.0, rate_limit_burst=1000,
                             events_max_s=0.3, events_poll_s=0.1)  # streams end soon
    headers: list[str] = []
    if mode == "keys":
        plaintext, record = new_key("fuzz")
        open_access_store(Settings(**kwargs)).add_key(record)
        headers = ["-H", f"Authorization: Bearer {plaintext}"]
    api = ApiServer(kwargs, tmp_path / "api.log").start()
    report = tmp_path / "report.json"
    try:
        run = subprocess.run(
            [*_schemathesis(), "run", str(SPEC_PATH), "--url", api.url, *headers,
             "--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED), "--checks", "all",
             "--exclude-checks", EXCLUDED_CHECKS, "--no-color", "--workers", "1",
             "--generation-database", "none", "--request-timeout", "30",
             "--report", "json", "--report-json-path", str(report)],
            capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=tmp_path,
            env={**os.environ, "SCHEMATHESIS_TELEMETRY": "false"})
    finally:
        api.stop()
    out = run.stdout + run.stderr
    summary = [line for line in out.splitlines() if "generated" in line or "passed" in line]
    print(f"schemathesis ({mode}): " + " | ".join(s.strip() for s in summary[-3:]))
    assert run.returncode == 0, out[-6000:]
    assert "0 failures" in out or "No issues found" in out or " passed" in out, out[-3000:]
    if report.is_file():
        data = json.loads(report.read_text())
        assert data, "empty schemathesis report"
    api_log = (tmp_path / "api.log").read_text(errors="replace")
    assert "Traceback" not in api_log, api_log[-4000:]
