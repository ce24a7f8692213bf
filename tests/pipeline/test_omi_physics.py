"""rigged.glb also carries the ragdoll as OMI_physics_body / OMI_physics_shape /
OMI_physics_joint (what Godot 4 reads), beside KHR_physics_rigid_bodies: the same bodies,
shapes, filters and joints on the same nodes, the fields the OMI drafts require, all five
extensions in extensionsUsed only, and 0 errors or warnings from the Khronos validator."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from autoragdoll.pipeline import ragdoll, samples, skinning
from autoragdoll.pipeline.export import gltf
from autoragdoll.pipeline.options import PipelineOptions
from tests.pipeline.test_gltf_export import assert_clean, validate

OMI_SHAPE_TYPES = {"box", "sphere", "capsule", "cylinder", "convex", "trimesh"}


def _doc(name: str, shape: str) -> tuple[dict[str, Any], bytes, Any]:
    sample = samples.make(name)
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    opts = PipelineOptions(shape=shape)
    doll = ragdoll.run(mesh, skel, options=opts)
    glb = gltf.export_glb(mesh, skel, skinning.run(mesh, skel, options=opts), doll, options=opts)
    return gltf.read_json(glb), glb, doll


def _ext(node: dict[str, Any], name: str) -> dict[str, Any]:
    return dict(node.get("extensions", {}).get(name, {}))


@pytest.mark.parametrize("shape", ["capsule", "ellipsoid", "box"])
@pytest.mark.parametrize("name", ["humanoid", "quadruped", "octopus"])
def test_omi_extensions_mirror_khr(name: str, shape: str, tmp_path: Path) -> None:
    doc, glb, doll = _doc(name, shape)
    assert set(doc["extensionsUsed"]) == {"KHR_implicit_shapes", "KHR_physics_rigid_bodies",
                                          "OMI_physics_body", "OMI_physics_shape",
                                          "OMI_physics_joint"}
    assert "extensionsRequired" not in doc
    ext = doc["extensions"]
    shapes = ext["OMI_physics_shape"]["shapes"]
    assert shapes == ext["KHR_implicit_shapes"]["shapes"]
    for s in shapes:  # type plus its own sub-object, in the OMI field names
        assert s["type"] in OMI_SHAPE_TYPES and set(s) == {"type", s["type"]}
        if s["type"] == "capsule":
            assert set(s["capsule"]) == {"height", "radiusTop", "radiusBottom"}
    khr = ext["KHR_physics_rigid_bodies"]
    assert ext["OMI_physics_joint"]["physicsJoints"] == khr["physicsJoints"]
    assert ext["OMI_physics_body"]["collisionFilters"] == khr["collisionFilters"]
    motions = colliders = joints = 0
    for i, node in enumerate(doc["nodes"]):
        k, body, joint = (_ext(node, n) for n in
                          ("KHR_physics_rigid_bodies", "OMI_physics_body", "OMI_physics_joint"))
        if "motion" in k:
            motions += 1
            assert body["motion"] == {"type": "dynamic", **k["motion"]}
        if "collider" in k:
            colliders += 1
            want = {"shape": k["collider"]["geometry"]["shape"]}
            if "collisionFilter" in k["collider"]:
                want["collisionFilter"] = k["collider"]["collisionFilter"]
            assert body["collider"] == want
        if "joint" in k:
            joints += 1
            assert joint == k["joint"] and {"joint", "connectedNode"} <= set(joint)
            assert joint["connectedNode"] != i and "OMI_physics_body" not in node.get("extensions", {})
        assert bool(body) == bool({"motion", "collider"} & set(k))
        assert bool(joint) == ("joint" in k)
    assert motions == colliders == len(doll.bodies)
    assert joints == len(doll.constraints) + len(doll.loops)
    assert_clean(validate(glb, tmp_path))


@pytest.mark.parametrize("kind", ["fixed", "point"])
def test_loop_constraints_are_omi_joints_too(kind: str, tmp_path: Path) -> None:
    """A loop constraint (weld or ball) is one more joint in both lists, locked alike."""
    import dataclasses

    from tests.pipeline.test_loop_constraints import _case

    mesh, skel, _, welded = _case()
    doll = dataclasses.replace(welded, loops=welded.loops[:-1] + (
        dataclasses.replace(welded.loops[-1], kind=kind),))
    opts = PipelineOptions()
    glb = gltf.export_glb(mesh, skel, skinning.run(mesh, skel, options=opts), doll, options=opts)
    doc = gltf.read_json(glb)
    omi = doc["extensions"]["OMI_physics_joint"]["physicsJoints"]
    assert omi == doc["extensions"]["KHR_physics_rigid_bodies"]["physicsJoints"]
    assert len(omi) == len(doll.constraints) + len(doll.loops)
    loop = omi[-1]["limits"]
    assert {"linearAxes": [0, 1, 2], "min": 0.0, "max": 0.0} in loop
    assert ({"angularAxes": [0, 1, 2], "min": 0.0, "max": 0.0} in loop) == (kind == "fixed")
    assert_clean(validate(glb, tmp_path))
