"""The hostile-input probe of issue 10 at the API (embedded mode, no worker): every case is
a 4xx problem at upload, never a 5xx, and nothing is queued for it. Options are finite and
in range at submission, and the server's mesh caps are ceilings that options only lower."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_stack import sample_bytes, settings_kwargs, submit

from autoragdoll.pipeline import glb, samples
from autoragdoll.service.api.errors import ProblemError
from autoragdoll.service.api.routes.artifacts import parse_range
from autoragdoll.service.app import create_app
from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem_type
from autoragdoll.service.settings import Settings
from tests.pipeline.hostile_meshes import HOSTILE, TETRA_OBJ

MESH = sample_bytes("humanoid", segments=6)
SERVER_MAX_VERTICES = 200_000
SERVER_MAX_FACES = 300_000
UPLOAD_STATUS = {"mesh-too-large": 413, "unreadable-mesh": 422, "unsupported-extension": 415}


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(**settings_kwargs(tmp_path / "data", None, max_upload_bytes=160_000_000,
                                          max_vertices=SERVER_MAX_VERTICES,
                                          max_faces=SERVER_MAX_FACES))
    with TestClient(create_app(settings)) as c:
        yield c


def assert_problem(r: Any, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"].startswith(PROBLEM_MEDIA_TYPE)
    body = r.json()
    assert body["type"] == problem_type(code), body
    return body


def no_jobs(client: TestClient) -> bool:
    return client.get("/v1/jobs").json()["items"] == []


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_upload_is_a_4xx_problem(client: TestClient, name: str) -> None:
    build, filename, code = HOSTILE[name]
    r = submit(client, build(), filename)
    assert_problem(r, UPLOAD_STATUS[code], code)
    assert no_jobs(client)


@pytest.mark.parametrize("raw", [
    '{"seed": ' + "[" * 100_000 + "]" * 100_000 + "}",
    "[" * 100_000 + "]" * 100_000,
    '{"seed": ' + "9" * 5000 + "}",
], ids=["deep-object", "deep-array", "seed-5000-digits"])
def test_hostile_options_json_is_422(client: TestClient, raw: str) -> None:
    r = client.post("/v1/jobs", files={"file": ("a.obj", MESH)}, data={"options": raw})
    assert_problem(r, 422, "invalid-request")
    assert no_jobs(client)


@pytest.mark.parametrize("options", [
    {"density": float("inf")}, {"density": 1e308}, {"total_mass": float("inf")},
    {"total_mass": float("nan")}, {"seed": -1}, {"unit_scale": 1e-300}, {"density": 0},
], ids=str)
def test_numbers_are_finite_and_in_range_at_submission(client: TestClient,
                                                       options: dict[str, Any]) -> None:
    raw = json.dumps(options)  # Infinity / NaN as Python's json writes them
    r = client.post("/v1/jobs", files={"file": ("a.obj", MESH)}, data={"options": raw})
    body = assert_problem(r, 422, "invalid-request")
    assert [e["loc"][:2] for e in body["errors"]] == [["options", next(iter(options))]]
    assert no_jobs(client)


def test_accepted_numbers_are_echoed_as_stored(client: TestClient) -> None:
    r = submit(client, MESH, options={"density": 1000.0, "total_mass": 80.0, "seed": 7})
    assert r.status_code == 202, r.text
    options = r.json()["options"]
    assert (options["density"], options["total_mass"], options["seed"]) == (1000.0, 80.0, 7)


@pytest.mark.parametrize("name,ceiling", [("max_vertices", SERVER_MAX_VERTICES),
                                          ("max_faces", SERVER_MAX_FACES)])
def test_server_caps_are_ceilings(client: TestClient, name: str, ceiling: int) -> None:
    r = submit(client, MESH, options={name: 10_000_000})  # within the model, over the server
    body = assert_problem(r, 422, "invalid-request")
    assert body["errors"][0]["loc"] == ["options", name] and str(ceiling) in body["errors"][0]["msg"]
    default = submit(client, MESH).json()["options"]
    assert default[name] == ceiling  # unset: the server's cap, not the options default
    lower = submit(client, TETRA_OBJ, options={name: 10}).json()["options"]
    assert lower[name] == 10


def test_declared_counts_are_checked_against_the_effective_caps(client: TestClient) -> None:
    obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * (SERVER_MAX_FACES + 1)
    assert_problem(submit(client, obj, "a.obj"), 413, "mesh-too-large")
    assert_problem(submit(client, obj[:200], "a.obj", options={"max_faces": 1}), 413,
                   "mesh-too-large")
    assert no_jobs(client)


@pytest.mark.parametrize("header", [
    "bytes=" + "9" * 5000 + "-", "bytes=0-" + "9" * 5000, "bytes=-" + "9" * 5000,
])
def test_range_positions_past_the_digit_limit(header: str) -> None:
    try:
        span = parse_range(header, 100)
    except ProblemError as exc:  # a start past the end: 416, not a ValueError
        assert exc.document["status"] == 416
    else:
        assert span == (0, 99)


def test_a_draco_glb_is_accepted_and_one_over_the_caps_is_413(client: TestClient) -> None:
    """Draco decodes in the worker; at upload only each payload's own header is read, and
    held to the server's caps however small the JSON's counts claim to be."""
    from tests.pipeline.draco_files import compress

    packed = compress(bytes(samples.humanoid(segments=10).mesh.export(file_type="glb")))
    assert submit(client, packed, "figure.glb").status_code == 202
    doc = json.loads(glb.json_chunk(packed))
    for accessor in doc["accessors"]:
        accessor["count"] = min(accessor["count"], 3)
    lying = glb.pack(json.dumps(doc).encode(), glb.bin_chunk(packed) or b"")
    r = submit(client, lying, "figure.glb", options={"max_faces": 100})
    assert_problem(r, 413, "mesh-too-large")
    assert "Draco primitive" in r.json()["detail"]
