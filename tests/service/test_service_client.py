"""The bulk client against a real deployment: submit, wait, download into OUT/<stem>/,
summary and exit status, and a rerun that skips what it already has."""

from __future__ import annotations

import io
import json
from pathlib import Path

from service_stack import Deployment, sample_bytes

from autoragdoll.service.client import MANIFEST_NAME, run_bulk, summary_table
from autoragdoll.service.serve import main as serve_main


def test_bulk_submit_downloads_reruns_and_reports_failures(deployment: Deployment,
                                                           tmp_path: Path, capsys) -> None:
    dep = deployment
    inputs = tmp_path / "in"
    inputs.mkdir()
    (inputs / "man.obj").write_bytes(sample_bytes("humanoid", segments=8))
    (inputs / "dog.stl").write_bytes(sample_bytes("quadruped", segments=8, file_type="stl"))
    (inputs / "junk.obj").write_bytes(b"\x00\x01 not a mesh " * 50)
    out = tmp_path / "out"
    files = sorted(inputs.iterdir())
    argv = ["submit", *map(str, files), "--server", dep.api.url, "--out", str(out),
            "--concurrency", "3", "--wait"]
    assert serve_main(argv) == 1  # junk.obj fails
    table = capsys.readouterr().out
    assert "junk.obj" in table and "3 file(s), 2 ok, 1 failed" in table
    for stem in ("man", "dog"):
        names = sorted(p.name for p in (out / stem).iterdir())
        assert names == ["diagnostics.json", "preview.glb", "ragdoll.json", "ragdoll.xml",
                         "rigged.glb", "skeleton.json", "timings.json"]
    assert not (out / "junk").exists()
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert {Path(k).name: v["status"] for k, v in manifest.items()} == {
        "man.obj": "succeeded", "dog.stl": "succeeded", "junk.obj": "failed"}
    jobs_before = len(dep.http.get("/v1/jobs", params={"limit": 1000}).json()["items"])

    good = [f for f in files if f.name != "junk.obj"]
    stream = io.StringIO()
    again = run_bulk(good, server=dep.api.url, out=out, concurrency=2, wait=True, stream=stream)
    assert [o.status for o in again] == ["skipped", "skipped"]
    assert "2/2" in stream.getvalue()  # the progress line
    jobs_after = len(dep.http.get("/v1/jobs", params={"limit": 1000}).json()["items"])
    assert jobs_after == jobs_before  # nothing resubmitted
    lines: list[str] = []
    summary_table(again, lines.append)
    assert lines[-1] == "2 file(s), 2 ok, 0 failed"
