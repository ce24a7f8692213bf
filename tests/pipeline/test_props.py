"""Meshes a glTF hangs rigidly from a bone (helmets, swords, shields) ride on the body they
are attached to and are not rigged; a robot built of such parts is still its own body."""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np
import trimesh

from autoragdoll.pipeline import mesh_io, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline

HAND = [-0.75, 1.42, 0.0]  # the sample humanoid's right hand (T-pose), in metres


def _figure() -> trimesh.Trimesh:
    return samples.make("humanoid", segments=8).mesh


def _sword() -> trimesh.Trimesh:
    """A blade 1.2 m long held in the right hand, pointing forward (+z)."""
    blade = trimesh.creation.box(extents=(0.06, 0.12, 1.2))
    blade.apply_translation([HAND[0], HAND[1], 0.55])
    return blade


def _gltf(skinned: trimesh.Trimesh, attached: list[trimesh.Trimesh],
          scenery: tuple[trimesh.Trimesh, ...] = ()) -> bytes:
    """A .gltf: node 0 the armature (children: the skinned mesh node 1 and joint 2), joint 2
    (the hips) -> joint 3 (the hand); every ``attached`` mesh is an unskinned node under
    the hand joint, every ``scenery`` mesh an unskinned node of the scene's own. Joints
    stand at the origin, so the meshes stay as given."""
    meshes = [skinned, *attached, *scenery]
    blob = b""
    views: list[dict[str, Any]] = []
    accessors: list[dict[str, Any]] = []

    def add(array: np.ndarray, **accessor: Any) -> int:
        nonlocal blob
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": array.nbytes})
        blob += array.tobytes()
        accessors.append({"bufferView": len(views) - 1, **accessor})
        return len(accessors) - 1

    prims = []
    for m in meshes:
        idx = np.asarray(m.faces, np.uint32).reshape(-1)
        pos = np.asarray(m.vertices, np.float32)
        i = add(idx, componentType=5125, count=len(idx), type="SCALAR")
        p = add(pos, componentType=5126, count=len(pos), type="VEC3",
                min=pos.min(0).tolist(), max=pos.max(0).tolist())
        prims.append({"primitives": [{"attributes": {"POSITION": p}, "indices": i}]})
    ibm = add(np.tile(np.eye(4, dtype=np.float32).reshape(-1), 2), componentType=5126, count=2,
              type="MAT4")
    props = [{"name": f"Prop{k}", "mesh": k + 1} for k in range(len(attached))]
    free = [{"name": f"Scenery{k}", "mesh": 1 + len(attached) + k} for k in range(len(scenery))]
    first_free = 4 + len(props)
    doc = {
        "asset": {"version": "2.0"}, "scene": 0,
        "scenes": [{"nodes": [0, *range(first_free, first_free + len(free))]}],
        "nodes": [{"name": "Armature", "children": [1, 2]},
                  {"name": "Body", "mesh": 0, "skin": 0},
                  {"name": "Hips", "children": [3]},
                  {"name": "Hand", "children": list(range(4, 4 + len(props)))}, *props,
                  *free],
        "meshes": prims, "skins": [{"joints": [2, 3], "inverseBindMatrices": ibm}],
        "buffers": [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
                     + base64.b64encode(blob).decode()}],
        "bufferViews": views, "accessors": accessors,
    }
    return json.dumps(doc).encode()


def _rigged_share(mesh: Any, part: trimesh.Trimesh) -> float:
    """Share of ``part``'s vertices that the loaded mesh rigs."""
    near = trimesh.proximity.ProximityQuery(trimesh.Trimesh(mesh.vertices, mesh.faces))
    _, index = near.vertex(np.asarray(part.vertices))
    return float(np.mean(np.asarray(mesh.rig_mask)[index]))


def test_a_sword_hanging_from_a_bone_is_carried_not_rigged() -> None:
    """The blade sticks out of the body's box (which would rig a separate limb), but it hangs
    from the hand joint unskinned: the loader keeps it unrigged, the figure is still a biped,
    and no joint stands out along the blade."""
    body, sword = _figure(), _sword()
    data = _gltf(body, [sword])
    mesh = mesh_io.load_mesh(data, file_type="gltf", options=PipelineOptions())
    assert _rigged_share(mesh, sword) == 0.0
    assert _rigged_share(mesh, body) == 1.0
    res = run_pipeline(MeshSource(data, "gltf"), PipelineOptions(physics_preview=False))
    assert res.skeleton.classification == "biped"
    assert float(np.max(res.skeleton.positions[:, 2])) < 0.3  # the blade reaches z = 1.15 m


def test_a_robot_of_parts_on_its_bones_is_rigged_as_its_body() -> None:
    """Only a small part is skinned (a hand), the figure itself hangs from the bones unskinned,
    as robot_expressive's parts do: the attached figure is the body and is rigged."""
    hand = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    hand.apply_translation(HAND)
    body = _figure()
    data = _gltf(hand, [body])
    mesh = mesh_io.load_mesh(data, file_type="gltf", options=PipelineOptions())
    assert _rigged_share(mesh, body) == 1.0
    res = run_pipeline(MeshSource(data, "gltf"), PipelineOptions(physics_preview=False))
    assert res.skeleton.classification == "biped"


def test_scenery_beside_a_skinned_figure_is_not_what_is_rigged() -> None:
    """An unskinned block of scenery 30 m away, with more surface than the figure (a stage,
    an exported level): the rig grows from the skinned figure, not from the biggest body, so
    the figure is rigged as a biped and the block is carried unrigged."""
    body = _figure()
    block = trimesh.creation.box(extents=(6.0, 3.0, 6.0))
    block.apply_translation([30.0, 1.5, -40.0])
    data = _gltf(body, [], scenery=(block,))
    mesh = mesh_io.load_mesh(data, file_type="gltf", options=PipelineOptions())
    assert _rigged_share(mesh, body) == 1.0
    assert _rigged_share(mesh, block) == 0.0
    res = run_pipeline(MeshSource(data, "gltf"), PipelineOptions(physics_preview=False))
    assert res.skeleton.classification == "biped"
    assert float(np.max(np.abs(res.skeleton.positions[:, 0]))) < 1.0  # the block is at x = 30


def _drone() -> tuple[trimesh.Trimesh, list[trimesh.Trimesh]]:
    """A ball 0.5 m across with three wing plates on each side, each 0.1 m from the next:
    one skinned mesh of seven separate bodies (a flying robot built of rigid parts)."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    plates = []
    for x in (0.45, 0.85, 1.25):
        for side in (-1.0, 1.0):
            plate = trimesh.creation.box(extents=(0.3, 0.05, 0.2))
            plate.apply_translation([side * x, 0.0, 0.0])
            plates.append(plate)
    return ball, plates


def test_skinned_parts_apart_from_the_body_are_rigged() -> None:
    """Wing plates skinned with the body but lying a gap apart from it (wider than the
    loader's touching margin) are what the artist rigged: every part is rigged, and the
    skeleton reaches the outermost plates on both sides."""
    ball, plates = _drone()
    data = _gltf(trimesh.util.concatenate([ball, *plates]), [])
    mesh = mesh_io.load_mesh(data, file_type="gltf", options=PipelineOptions())
    for part in (ball, *plates):
        assert _rigged_share(mesh, part) == 1.0
    res = run_pipeline(MeshSource(data, "gltf"), PipelineOptions(physics_preview=False))
    x = np.asarray(res.skeleton.positions)[:, 0]
    assert x.min() < -1.0 and x.max() > 1.0  # the outer plates span |x| 1.1-1.4 m
