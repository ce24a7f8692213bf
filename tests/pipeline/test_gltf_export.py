"""Rigged GLB export: Khronos validator clean, skin and skeleton round-trip, frame, physics."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import samples, skinning
from autoragdoll.pipeline.export import gltf
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.ragdoll import swing_axes
from autoragdoll.pipeline.results import (
    Body,
    Constraint,
    ContactFriction,
    Mesh,
    Ragdoll,
    Skeleton,
    SkinWeights,
    frozen_array,
)

REPO = Path(__file__).resolve().parents[2]
VALIDATOR_SCRIPT = REPO / "tests" / "pipeline" / "validate_gltf.mjs"
VALIDATOR_PACKAGE = REPO / "node_modules" / "gltf-validator"
OPTIONS = PipelineOptions()
SHAPES = ("capsule", "ellipsoid", "box", "sphere")
FRICTION = ContactFriction(0.9, 0.01, 0.01)


# ---------------------------------------------------------------- validator


@cache
def _validator_problem() -> str | None:
    """None when the validator can run, after one `npm ci` attempt; else why not."""
    if shutil.which("node") is None:
        return "node is not installed"
    if not VALIDATOR_PACKAGE.is_dir() and shutil.which("npm") is not None:
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=REPO, capture_output=True,
                       timeout=300, check=False)
    if not VALIDATOR_PACKAGE.is_dir():
        return f"{VALIDATOR_PACKAGE} missing (run `npm ci` at the repository root)"
    return None


def validate(glb: bytes, tmp_path: Path) -> dict[str, Any]:
    """The Khronos validator's JSON report on ``glb``.

    Fails when the validator cannot run under CI=true; elsewhere skips with the reason.
    """
    problem = _validator_problem()
    if problem is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"glTF validator unavailable in CI: {problem}")
        pytest.skip(f"glTF validator unavailable: {problem}")
    path = tmp_path / "out.glb"
    path.write_bytes(glb)
    run = subprocess.run(["node", str(VALIDATOR_SCRIPT), str(path)], cwd=REPO,
                         capture_output=True, text=True, timeout=120, check=True)
    return dict(json.loads(run.stdout))


def assert_clean(report: dict[str, Any]) -> None:
    errors = [m for m in report["issues"]["messages"] if m["severity"] == 0]
    assert report["issues"]["numErrors"] == 0, errors
    unknown = {m["code"] for m in report["issues"]["messages"] if m["severity"] == 1}
    assert not unknown, report["issues"]["messages"]


# ---------------------------------------------------------------- inputs


def hand_ragdoll(skel: Skeleton) -> Ragdoll:
    """One body per bone-driving joint (shapes cycling through all four), on its first bone,
    local Y along the bone; a constraint to each body's parent body; one disabled pair."""
    parents = np.asarray(skel.parents)
    pos = np.asarray(skel.positions)
    drivers = [j for j in range(len(parents)) if (parents == j).any()]
    index = {j: i for i, j in enumerate(drivers)}
    bodies, constraints = [], []
    for i, j in enumerate(drivers):
        child = int(np.flatnonzero(parents == j)[0])
        bone = pos[child] - pos[j]
        length = float(np.linalg.norm(bone))
        rot, _ = Rotation.align_vectors([bone / length], [[0.0, 1.0, 0.0]])
        shape = SHAPES[i % len(SHAPES)]
        size = {"capsule": [0.04, 0.3 * length], "ellipsoid": [0.05, 0.5 * length, 0.04],
                "box": [0.05, 0.5 * length, 0.03], "sphere": [0.5 * length]}[shape]
        mass = 2.0 + i
        bodies.append(Body(
            name=skel.names[j], joint=j, shape=shape, size=frozen_array(size),
            position=frozen_array(pos[j] + 0.5 * bone), rotation=frozen_array(rot.as_quat()),
            mass=mass, inertia=frozen_array([0.1 * mass, 0.05 * mass, 0.1 * mass]),
            linear_damping=0.05, angular_damping=0.1, friction=FRICTION))
        up = int(parents[j])
        while up >= 0 and up not in index:
            up = int(parents[up])
        if up >= 0:
            s1, s2 = swing_axes(bodies[-1].axes, bone / length)
            constraints.append(Constraint(
                parent=index[up], child=i, pivot=frozen_array(pos[j]),
                twist_axis=frozen_array(bone / length), swing_axis1=frozen_array(s1),
                swing_axis2=frozen_array(s2), swing_span1=0.5 + 0.01 * i,
                swing_span2=0.7, twist_span=0.3, friction_torque=0.2))
    disabled = ((0, len(bodies) - 1),) if len(bodies) > 2 else ()
    return Ragdoll(bodies=tuple(bodies), constraints=tuple(constraints),
                   disabled_collisions=disabled, root=0, up=frozen_array([0.0, 1.0, 0.0]),
                   gravity=9.81, vertical_span=(0.0, 1.8), friction=FRICTION)


@cache
def rigged(name: str) -> tuple[Mesh, Skeleton, SkinWeights, Ragdoll]:
    sample = samples.make(name)
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    return mesh, skel, skinning.run(mesh, skel, options=OPTIONS), hand_ragdoll(skel)


def export(name: str, **changes: Any) -> bytes:
    mesh, skel, skin, doll = rigged(name)
    return gltf.export_glb(replace(mesh, **changes), skel, skin, doll, options=OPTIONS)


def load(glb: bytes) -> pygltflib.GLTF2:
    return pygltflib.GLTF2.load_from_bytes(glb)


def read_accessor(doc: pygltflib.GLTF2, index: int) -> np.ndarray:
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    dtype = {pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_BYTE: np.uint8,
             pygltflib.UNSIGNED_SHORT: np.uint16, pygltflib.UNSIGNED_INT: np.uint32}
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = view.byteOffset + (acc.byteOffset or 0)
    data = np.frombuffer(doc.binary_blob(), dtype[acc.componentType], acc.count * width, start)
    return data.reshape(acc.count, width)


def node_matrix(node: pygltflib.Node, rotation: np.ndarray | None = None) -> np.ndarray:
    m = np.eye(4)
    q = node.rotation if rotation is None else rotation
    if q is not None:
        m[:3, :3] = Rotation.from_quat(q).as_matrix()
    if node.translation is not None:
        m[:3, 3] = node.translation
    return m


def world_matrices(doc: pygltflib.GLTF2, rotations: dict[int, np.ndarray] | None = None
                   ) -> dict[int, np.ndarray]:
    rotations = rotations or {}
    out: dict[int, np.ndarray] = {}

    def walk(i: int, parent: np.ndarray) -> None:
        out[i] = parent @ node_matrix(doc.nodes[i], rotations.get(i))
        for c in doc.nodes[i].children:
            walk(c, out[i])

    for root in doc.scenes[doc.scene].nodes:
        walk(root, np.eye(4))
    return out


# ---------------------------------------------------------------- validator-clean outputs


@pytest.mark.parametrize("name", samples.NAMES)
def test_samples_validate_clean(name: str, tmp_path: Path) -> None:
    report = validate(export(name), tmp_path)
    assert_clean(report)
    assert report["info"]["hasSkins"] and report["info"]["animationCount"] == 1
    codes = {m["code"] for m in report["issues"]["messages"]}
    assert "UNSUPPORTED_EXTENSION" in codes  # the physics drafts: info only, not errors


def test_uv_and_colour_are_exported(tmp_path: Path) -> None:
    mesh = rigged("humanoid")[0]
    v = mesh.vertices
    uv = np.column_stack([(np.arctan2(v[:, 2], v[:, 0]) + np.pi) / (2 * np.pi), v[:, 1] / 1.8])
    color = (0.2, 0.5, 0.7, 1.0)
    glb = export("humanoid", uv=frozen_array(uv), color=frozen_array(color))
    assert_clean(validate(glb, tmp_path))
    doc = load(glb)
    prim = doc.meshes[0].primitives[0]
    got = read_accessor(doc, prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(got[:, 0], uv[:, 0], atol=1e-6)
    np.testing.assert_allclose(got[:, 1], 1.0 - uv[:, 1], atol=1e-6)  # glTF v runs down
    np.testing.assert_allclose(doc.materials[prim.material].pbrMetallicRoughness.baseColorFactor,
                               color)


def test_plain_material_without_uv() -> None:
    doc = load(export("quadruped"))
    prim = doc.meshes[0].primitives[0]
    assert prim.attributes.TEXCOORD_0 is None
    assert doc.materials[prim.material].pbrMetallicRoughness.baseColorFactor is not None


def z_up(name: str) -> tuple[Mesh, Skeleton, Ragdoll, np.ndarray]:
    """The sample turned so its up is +Z, with the turn (world +Y -> +Z)."""
    mesh, skel, _, doll = rigged(name)
    turn = Rotation.from_euler("x", 90, degrees=True)
    m = turn.as_matrix()
    zmesh = replace(mesh, vertices=frozen_array(mesh.vertices @ m.T),
                    normals=frozen_array(mesh.normals @ m.T), up=frozen_array([0.0, 0.0, 1.0]))
    zskel = replace(skel, positions=frozen_array(skel.positions @ m.T),
                    up=frozen_array([0.0, 0.0, 1.0]))
    bodies = tuple(replace(b, position=frozen_array(m @ b.position),
                           rotation=frozen_array((turn * Rotation.from_quat(b.rotation)).as_quat()))
                   for b in doll.bodies)
    cons = tuple(replace(c, pivot=frozen_array(m @ c.pivot), twist_axis=frozen_array(m @ c.twist_axis))
                 for c in doll.constraints)
    return zmesh, zskel, replace(doll, bodies=bodies, constraints=cons), m


def test_non_y_up_input_is_turned_y_up(tmp_path: Path) -> None:
    mesh, skel, skin, doll = rigged("humanoid")
    zmesh, zskel, zdoll, _ = z_up("humanoid")
    glb = gltf.export_glb(zmesh, zskel, skin, zdoll, options=OPTIONS)
    assert_clean(validate(glb, tmp_path))
    doc = load(glb)
    prim = doc.meshes[0].primitives[0]
    np.testing.assert_allclose(read_accessor(doc, prim.attributes.POSITION), mesh.vertices, atol=1e-5)
    np.testing.assert_allclose(read_accessor(doc, prim.attributes.NORMAL), mesh.normals, atol=1e-4)
    world = world_matrices(doc)
    joints = doc.skins[0].joints
    np.testing.assert_allclose([world[n][:3, 3] for n in joints], skel.positions, atol=1e-9)
    y_up = load(gltf.export_glb(mesh, skel, skin, doll, options=OPTIONS))
    body_nodes = [i for i, n in enumerate(doc.nodes) if (n.name or "").startswith("body_")]
    y_world = world_matrices(y_up)
    for i in body_nodes:
        np.testing.assert_allclose(world[i], y_world[i], atol=1e-9)


def test_many_joints_use_unsigned_short(tmp_path: Path) -> None:
    mesh = rigged("humanoid")[0]
    count = 300
    y = np.linspace(0.0, 1.8, count)
    skel = Skeleton(names=tuple(f"j{i}" for i in range(count)),
                    parents=frozen_array(np.arange(count) - 1, np.int64),
                    positions=frozen_array(np.column_stack([np.zeros(count), y, np.zeros(count)])),
                    root=0, vertex_joint=frozen_array(np.zeros(len(mesh.vertices)), np.int64),
                    up=frozen_array([0.0, 1.0, 0.0]))
    nearest = np.clip(np.searchsorted(y, mesh.vertices[:, 1]) - 1, 0, count - 2)
    joints = np.zeros((len(nearest), 4), np.int64)
    joints[:, 0] = nearest
    weights = np.zeros((len(nearest), 4))
    weights[:, 0] = 1.0
    skin = SkinWeights(joints=frozen_array(joints), weights=frozen_array(weights))
    glb = gltf.export_glb(mesh, skel, skin, hand_ragdoll(skel), options=OPTIONS)
    assert_clean(validate(glb, tmp_path))
    doc = load(glb)
    acc = doc.accessors[doc.meshes[0].primitives[0].attributes.JOINTS_0]
    assert acc.componentType == pygltflib.UNSIGNED_SHORT


# ---------------------------------------------------------------- round trips


def _dense(joints: np.ndarray, weights: np.ndarray, count: int) -> np.ndarray:
    out = np.zeros((len(weights), count))
    np.add.at(out, (np.repeat(np.arange(len(weights)), 4), joints.astype(np.int64).ravel()),
              weights.astype(np.float64).ravel())
    return out


@pytest.mark.parametrize("name", samples.NAMES)
def test_skin_round_trips(name: str) -> None:
    mesh, skel, skin, _ = rigged(name)
    doc = load(export(name))
    prim = doc.meshes[0].primitives[0]
    w = read_accessor(doc, prim.attributes.WEIGHTS_0)
    j = read_accessor(doc, prim.attributes.JOINTS_0)
    assert len(w) == len(mesh.vertices) == len(j)
    assert np.isfinite(w).all() and (w >= 0).all()
    assert (w.sum(axis=1, dtype=np.float32) == np.float32(1.0)).all()
    assert (j[w > 0] < len(skel.names)).all()
    assert (j[w == 0] == 0).all()
    np.testing.assert_allclose(_dense(j, w, len(skel.names)),
                               _dense(skin.joints, skin.weights, len(skel.names)), atol=1e-6)
    pos = doc.accessors[prim.attributes.POSITION]
    verts = read_accessor(doc, prim.attributes.POSITION)
    np.testing.assert_allclose(pos.min, verts.min(axis=0))
    np.testing.assert_allclose(pos.max, verts.max(axis=0))


@pytest.mark.parametrize("name", samples.NAMES)
def test_skeleton_round_trips(name: str) -> None:
    _, skel, _, _ = rigged(name)
    doc = load(export(name))
    skin = doc.skins[0]
    joints = skin.joints
    assert len(joints) == len(skel.names)
    assert [doc.nodes[n].name for n in joints] == list(skel.names)
    assert skin.skeleton == joints[skel.root]
    parent_of = {c: p for p, node in enumerate(doc.nodes) for c in node.children}
    for j, n in enumerate(joints):
        p = skel.parents[j]
        assert parent_of.get(n) == (joints[p] if p >= 0 else None)
        assert doc.nodes[n].rotation is None
    scene_roots = doc.scenes[doc.scene].nodes
    mesh_node = next(i for i, n in enumerate(doc.nodes) if n.mesh is not None)
    assert mesh_node in scene_roots and doc.nodes[mesh_node].skin == 0
    world = world_matrices(doc)
    ibm = read_accessor(doc, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    for k, n in enumerate(joints):
        np.testing.assert_allclose(ibm[k] @ world[n], np.eye(4), atol=1e-6)


def test_output_is_deterministic() -> None:
    assert export("octopus") == export("octopus")
    mesh, skel, skin, doll = rigged("octopus")
    again = gltf.export_glb(mesh, skel, skin, hand_ragdoll(skel), options=PipelineOptions())
    assert again == export("octopus")


# ---------------------------------------------------------------- animation


def _skinned(doc: pygltflib.GLTF2, rotations: dict[int, np.ndarray]) -> np.ndarray:
    """Linear-blend-skinned vertex positions with the given joint node rotations."""
    prim = doc.meshes[0].primitives[0]
    v = read_accessor(doc, prim.attributes.POSITION).astype(np.float64)
    w = read_accessor(doc, prim.attributes.WEIGHTS_0).astype(np.float64)
    j = read_accessor(doc, prim.attributes.JOINTS_0).astype(np.int64)
    world = world_matrices(doc, rotations)
    ibm = read_accessor(doc, doc.skins[0].inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    mats = np.stack([world[n] @ ibm[k] for k, n in enumerate(doc.skins[0].joints)])
    blend = np.einsum("vk,vkab->vab", w, mats[j])
    return np.einsum("vab,vb->va", blend, np.column_stack([v, np.ones(len(v))]))[:, :3]


def test_limb_wave_animation_deforms_the_limbs() -> None:
    _, skel, _, _ = rigged("humanoid")
    doc = load(export("humanoid"))
    anim = doc.animations[0]
    joints = doc.skins[0].joints
    targets = [ch.target.node for ch in anim.channels]
    limbs = gltf.limb_joints(skel)
    assert sorted(skel.names[j] for j in limbs) == ["chest", "hip_l", "hip_r"]
    assert targets == [joints[j] for j in limbs]
    peak: dict[int, np.ndarray] = {}
    for ch in anim.channels:
        sampler = anim.samplers[ch.sampler]
        assert sampler.interpolation == "LINEAR" and ch.target.path == "rotation"
        t = read_accessor(doc, sampler.input)[:, 0]
        q = read_accessor(doc, sampler.output).astype(np.float64)
        assert t[0] == 0.0 and t[-1] == pytest.approx(gltf.ANIMATION_SECONDS)
        np.testing.assert_array_equal(q[0], q[-1])
        angle = np.degrees(Rotation.from_quat(q).magnitude())
        assert angle.max() == pytest.approx(30.0, abs=1.0)
        peak[ch.target.node] = q[np.argmax(angle)]
    rest = _skinned(doc, {})
    positions = doc.meshes[0].primitives[0].attributes.POSITION
    np.testing.assert_allclose(rest, read_accessor(doc, positions), atol=1e-5)
    skin = rigged("humanoid")[2]
    for j in limbs:  # one limb at its peak: exactly the vertices it weighs on move
        subtree = {j}
        for k in range(len(skel.names)):
            if any(p in subtree for p in _ancestors(skel, k)):
                subtree.add(k)
        share = np.where(np.isin(skin.joints, sorted(subtree)), skin.weights, 0.0).sum(axis=1)
        moved = np.linalg.norm(_skinned(doc, {joints[j]: peak[joints[j]]}) - rest, axis=1)
        assert moved[share == 0.0].max() < 1e-5
        assert np.median(moved[share == 1.0]) > 0.05
    both = _skinned(doc, peak)
    v = rest
    feet, hands = v[:, 1] < 0.15, np.abs(v[:, 0]) > 0.7
    moved = np.linalg.norm(both - rest, axis=1)
    assert moved[feet].min() > 0.1 and moved[hands].min() > 0.1


def _ancestors(skel: Skeleton, k: int) -> list[int]:
    out = []
    while skel.parents[k] >= 0:
        k = int(skel.parents[k])
        out.append(k)
    return out


def test_no_animation_when_disabled() -> None:
    mesh, skel, skin, doll = rigged("quadruped")
    doc = load(gltf.export_glb(mesh, skel, skin, doll, options=PipelineOptions(test_animation=False)))
    assert not doc.animations


# ---------------------------------------------------------------- physics


def test_ragdoll_is_embedded_with_the_physics_drafts() -> None:
    mesh, skel, skin, doll = rigged("humanoid")
    doc = load(export("humanoid"))
    assert set(doc.extensionsUsed) == set(gltf.PHYSICS_EXTENSIONS)
    assert not doc.extensionsRequired
    shapes = doc.extensions["KHR_implicit_shapes"]["shapes"]
    physics = doc.extensions["KHR_physics_rigid_bodies"]
    world = world_matrices(doc)
    joint_nodes = doc.skins[0].joints
    body_nodes = [i for i, n in enumerate(doc.nodes) if (n.name or "").startswith("body_")]
    assert len(body_nodes) == len(doll.bodies)
    parent_of = {c: p for p, node in enumerate(doc.nodes) for c in node.children}
    for node_index, body in zip(body_nodes, doll.bodies, strict=True):
        node = doc.nodes[node_index]
        assert parent_of[node_index] == joint_nodes[body.joint]
        np.testing.assert_allclose(world[node_index][:3, 3], body.position, atol=1e-9)
        np.testing.assert_allclose(world[node_index][:3, :3],
                                   Rotation.from_quat(body.rotation).as_matrix(), atol=1e-9)
        # the motion is on the skin joint's node, so simulating the file moves the skin
        assert not (node.extensions or {}).get("KHR_physics_rigid_bodies")
        joint = joint_nodes[body.joint]
        motion = doc.nodes[joint].extensions["KHR_physics_rigid_bodies"]["motion"]
        assert motion["mass"] == pytest.approx(body.mass)
        np.testing.assert_allclose(motion["inertiaDiagonal"], body.inertia)
        frame = world[joint]
        np.testing.assert_allclose(frame[:3, :3] @ motion["centerOfMass"] + frame[:3, 3],
                                   body.position, atol=1e-9)
        np.testing.assert_allclose(
            frame[:3, :3] @ Rotation.from_quat(motion["inertiaOrientation"]).as_matrix(),
            Rotation.from_quat(body.rotation).as_matrix(), atol=1e-9)
        assert doc.nodes[joint].extras["angularDamping"] == pytest.approx(body.angular_damping)
        (collider_node,) = [c for c in node.children
                            if doc.nodes[c].name.startswith("collider_")]
        collider = doc.nodes[collider_node].extensions["KHR_physics_rigid_bodies"]["collider"]
        shape = shapes[collider["geometry"]["shape"]]
        axis = world[collider_node][:3, 1]  # the shape's local Y in the world
        _check_shape(shape, body, axis)
    assert len(physics["physicsJoints"]) == len(doll.constraints)
    assert len(physics["collisionFilters"]) == len(doll.bodies)
    _check_joints(doc, doll, world, physics)
    moving = assert_skin_follows_bodies(gltf.read_json(export("humanoid")), skin)
    assert moving == {joint_nodes[b.joint] for b in doll.bodies}


def assert_skin_follows_bodies(doc: dict[str, Any], skin: SkinWeights) -> set[int]:
    """Every joint the skin uses moves with a rigid body (its own node's motion, or its
    nearest ancestor's), so simulating the GLB drives the skinned mesh; returns the
    motion nodes."""
    nodes = doc["nodes"]
    parent_of = {c: p for p, n in enumerate(nodes) for c in n.get("children", [])}
    moving = {i for i, n in enumerate(nodes)
              if "motion" in n.get("extensions", {}).get("KHR_physics_rigid_bodies", {})}
    joint_nodes = doc["skins"][0]["joints"]
    for j in np.unique(np.asarray(skin.joints)[np.asarray(skin.weights) > 0]):
        k = joint_nodes[int(j)]
        while k not in moving:
            assert k in parent_of, f"skin joint {nodes[joint_nodes[int(j)]]['name']} moves with no body"
            k = parent_of[k]
    return moving


def _check_shape(shape: dict[str, Any], body: Body, axis: np.ndarray) -> None:
    kind, size = shape["type"], np.asarray(body.size)
    body_axes = Rotation.from_quat(body.rotation).as_matrix()
    if body.shape == "box":
        assert kind == "box"
        np.testing.assert_allclose(shape["box"]["size"], 2 * size)
    elif body.shape == "sphere":
        assert kind == "sphere" and shape["sphere"]["radius"] == pytest.approx(size[0])
    elif body.shape == "capsule":
        assert kind == "capsule"
        assert shape["capsule"]["height"] == pytest.approx(2 * size[1])
        np.testing.assert_allclose(axis, body_axes[:, 1], atol=1e-9)
    else:  # ellipsoid -> capsule along its longest radius, covering it
        k = int(np.argmax(size))
        if kind == "sphere":  # the two largest radii are equal
            assert np.sort(size)[-2] == pytest.approx(size[k])
            assert shape["sphere"]["radius"] == pytest.approx(size[k])
            return
        cap = shape["capsule"]
        assert kind == "capsule" and cap["radiusTop"] == cap["radiusBottom"]
        assert cap["height"] + 2 * cap["radiusTop"] == pytest.approx(2 * size[k])
        assert cap["radiusTop"] >= np.delete(size, k).max() - 1e-12
        np.testing.assert_allclose(np.abs(axis @ body_axes[:, k]), 1.0, atol=1e-9)


def _check_joints(doc: pygltflib.GLTF2, doll: Ragdoll, world: dict[int, np.ndarray],
                  physics: dict[str, Any]) -> None:
    jointed = [i for i, n in enumerate(doc.nodes)
               if "joint" in ((n.extensions or {}).get("KHR_physics_rigid_bodies") or {})]
    assert len(jointed) == len(doll.constraints)
    for i, c in zip(jointed, doll.constraints, strict=True):
        spec = doc.nodes[i].extensions["KHR_physics_rigid_bodies"]["joint"]
        other = spec["connectedNode"]
        np.testing.assert_allclose(world[i], world[other], atol=1e-9)  # frames meet at bind
        np.testing.assert_allclose(world[i][:3, 3], c.pivot, atol=1e-9)
        np.testing.assert_allclose(world[i][:3, 0], c.twist_axis, atol=1e-9)
        limits = physics["physicsJoints"][spec["joint"]]["limits"]
        angular = {tuple(lim["angularAxes"]): lim for lim in limits if "angularAxes" in lim}
        for axis, span in ((0, c.twist_span), (1, c.swing_span1), (2, c.swing_span2)):
            assert angular[(axis,)]["max"] == pytest.approx(span)
            assert angular[(axis,)]["min"] == pytest.approx(-span)
        linear = [lim for lim in limits if "linearAxes" in lim]
        assert linear == [{"linearAxes": [0, 1, 2], "min": 0.0, "max": 0.0}]


def test_real_ragdoll_stage_exports_clean(tmp_path: Path) -> None:
    from autoragdoll.pipeline import ragdoll

    mesh, skel, skin, _ = rigged("quadruped")
    doll = ragdoll.run(mesh, skel, options=OPTIONS)
    glb = gltf.export_glb(mesh, skel, skin, doll, options=OPTIONS)
    assert_clean(validate(glb, tmp_path))
    doc = load(glb)
    frame = [i for i, n in enumerate(doc.nodes)
             if "joint" in ((n.extensions or {}).get("KHR_physics_rigid_bodies") or {})]
    world = world_matrices(doc)
    for i, c in zip(frame, doll.constraints, strict=True):
        np.testing.assert_allclose(world[i][:3, 1], c.swing_axis1, atol=1e-9)
        np.testing.assert_allclose(world[i][:3, 2], c.swing_axis2, atol=1e-9)
