"""The bone_names option over HTTP: accepted, echoed on the job, refused when unknown."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_stack import sample_bytes, submit

from autoragdoll.service.problems import problem_type

OBJ = sample_bytes("humanoid", segments=8)


@pytest.mark.parametrize("scheme", ["standard", "vrm", "mixamo", "unreal"])
def test_bone_names_option_is_accepted_and_echoed(api: TestClient, scheme: str) -> None:
    r = submit(api, OBJ, "figure.obj", options={"bone_names": scheme})
    assert r.status_code == 202, r.text
    assert r.json()["options"]["bone_names"] == scheme


def test_unknown_bone_names_is_422(api: TestClient) -> None:
    r = submit(api, OBJ, "figure.obj", options={"bone_names": "blender"})
    assert r.status_code == 422 and r.json()["type"] == problem_type("invalid-request")
    assert "bone_names" in r.text


def test_spec_documents_the_option(api: TestClient) -> None:
    from autoragdoll.service.openapi_dump import current_spec

    props = current_spec()["components"]["schemas"]["PipelineOptions"]["properties"]
    assert props["bone_names"]["enum"] == ["standard", "vrm", "mixamo", "unreal"]


def test_cli_flag_names_the_joints(tmp_path: Path) -> None:
    import json

    from autoragdoll.service.cli import main

    assert main(["sample", "humanoid", "-o", str(tmp_path / "h.glb"), "--segments", "12"]) == 0
    assert main(["rig", str(tmp_path / "h.glb"), "-o", str(tmp_path / "out"),
                 "--bone-names", "mixamo"]) == 0
    doc = json.loads((tmp_path / "out" / "skeleton.json").read_text())
    assert doc["root"] == "mixamorig:Hips" and doc["humanoid"]["leftHand"] == "mixamorig:LeftHand"
    assert "mixamorig:LeftUpLeg" in (tmp_path / "out" / "ragdoll.xml").read_text()
