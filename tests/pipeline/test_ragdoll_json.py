"""ragdoll.json: valid against its committed schema, deterministic, and faithful to the Ragdoll."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from autoragdoll.pipeline import ragdoll, samples
from autoragdoll.pipeline.export import mjcf, ragdoll_json
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.ragdoll import physics
from autoragdoll.pipeline.results import Ragdoll, Skeleton

SCHEMA = Path(__file__).resolve().parents[2] / "openapi" / "ragdoll.schema.json"
REL = 1e-5


@cache
def _case(name: str, shape: str) -> tuple[Ragdoll, Skeleton]:
    s = samples.make(name)
    mesh, skel = samples.to_mesh(s), samples.true_skeleton(s)
    return ragdoll.run(mesh, skel, options=PipelineOptions(shape=shape)), skel


def _doc(name: str, shape: str) -> dict[str, Any]:
    return json.loads(ragdoll_json.to_json(*_case(name, shape)))


def test_schema_is_valid_draft_2020_12() -> None:
    schema = json.loads(SCHEMA.read_text())
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("shape", ["capsule", "ellipsoid", "box"])
@pytest.mark.parametrize("name", ["humanoid", "quadruped", "octopus"])
def test_document_validates_and_matches_the_ragdoll(name: str, shape: str) -> None:
    doll, skel = _case(name, shape)
    doc = _doc(name, shape)
    jsonschema.Draft202012Validator(json.loads(SCHEMA.read_text())).validate(doc)
    assert doc["units"] == {"length": "m", "mass": "kg", "time": "s", "angle": "rad"}
    assert np.allclose(doc["gravity"], -doll.gravity * np.asarray(skel.up))
    names = [b["name"] for b in doc["bodies"]]
    assert len(set(names)) == len(names) and doc["root"] == names[doll.root]
    for b, body in zip(doc["bodies"], doll.bodies, strict=True):
        assert b["bone"] == skel.names[body.joint]
        assert np.allclose(b["position"], body.position, rtol=REL, atol=1e-9)
        assert abs(np.linalg.norm(b["rotation"]) - 1.0) < 1e-5
        assert b["mass"] == pytest.approx(body.mass, rel=REL)
        assert b["shape"]["type"] == body.shape
    for c, con in zip(doc["constraints"], doll.constraints, strict=True):
        assert (c["parent"], c["child"]) == (names[con.parent], names[con.child])
        frame = np.array([c["twist_axis"], c["swing_axis1"], c["swing_axis2"]])
        assert np.allclose(frame @ frame.T, np.eye(3), atol=1e-5)
        assert np.linalg.det(frame) == pytest.approx(1.0, abs=1e-5)
        assert c["swing_span1"] == pytest.approx(con.swing_span1, rel=REL)
        assert c["friction_torque"] == pytest.approx(con.friction_torque, rel=REL)
        assert c["swing_axis1"] == pytest.approx(list(con.swing_axis1), rel=REL, abs=1e-6)
        assert c["swing_axis2"] == pytest.approx(list(con.swing_axis2), rel=REL, abs=1e-6)
        assert c["friction_torque"] > 0.0
    pairs = {tuple(sorted(p)) for p in doc["disabled_collisions"]}
    assert pairs == {tuple(sorted((c["parent"], c["child"]))) for c in doc["constraints"]}


def test_bytes_are_deterministic_rounded_and_end_with_newline() -> None:
    s = samples.make("octopus")
    mesh, skel = samples.to_mesh(s), samples.true_skeleton(s)
    a = ragdoll_json.to_json(ragdoll.run(mesh, skel, options=PipelineOptions()), skel)
    b = ragdoll_json.to_json(ragdoll.run(mesh, skel, options=PipelineOptions()), skel)
    assert a == b and a.endswith(b"}\n")

    def numbers(x: Any) -> list[float]:
        if isinstance(x, float):
            return [x]
        if isinstance(x, dict):
            return [v for y in x.values() for v in numbers(y)]
        if isinstance(x, list):
            return [v for y in x for v in numbers(y)]
        return []

    for v in numbers(json.loads(a)):
        assert float(f"{v:.6g}") == v


@pytest.mark.parametrize("name", ["humanoid", "quadruped"])
def test_contact_friction_is_in_the_document_and_the_mjcf(name: str) -> None:
    doll, skel = _case(name, "capsule")
    doc = _doc(name, "capsule")
    geoms = {g.get("name"): g for g in ET.fromstring(mjcf.to_mjcf(doll, skel)).iter("geom")}
    for b, body in zip(doc["bodies"], doll.bodies, strict=True):
        f = b["friction"]
        want = [body.friction.sliding, body.friction.torsional, body.friction.rolling]
        assert [f["sliding"], f["torsional"], f["rolling"]] == pytest.approx(want, rel=REL)
        assert f["rolling"] >= physics.ROUND_FRICTION_SHARE * float(body.size[0]) * (1 - REL)
        assert [float(x) for x in geoms[body.name].get("friction").split()] == pytest.approx(want, rel=REL)
    radii = [float(body.size[0]) for body in doll.bodies]
    rolling = [b["friction"]["rolling"] for b in doc["bodies"]]
    assert rolling[int(np.argmax(radii))] == max(rolling)
