"""A skinned glTF mesh stands where its skin puts it (glTF ignores the mesh node's transform)."""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np
import pytest
import trimesh

from autoragdoll.pipeline import bind_pose, glb, mesh_io, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline

# A Blender export of a Mixamo character: the armature turned +90 degrees about X, scaled 0.01.
ARMATURE = {"rotation": [0.7071068, 0.0, 0.0, 0.7071068], "scale": [0.01, 0.01, 0.01]}
HIPS = [0.0, 0.0, 100.0]  # the root joint, in the armature's (centimetre, Z-up) frame


def _trs(node: dict[str, Any]) -> np.ndarray:
    return bind_pose.node_worlds({"nodes": [node]})[0]


def _skinned_gltf(figure: trimesh.Trimesh, *, ibm: np.ndarray | None, armature: dict[str, Any],
                  child_rotation: list[float] | None = None,
                  ibm_accessor: dict[str, Any] | None = None) -> bytes:
    """A .gltf: node 0 the armature (children: mesh node 1, joint 2), joint 2 -> joint 3;
    mesh 0 skinned by skin 0 over joints 2 and 3 with inverse bind matrices ``ibm``."""
    pos = np.asarray(figure.vertices, np.float32)
    idx = np.asarray(figure.faces, np.uint32).reshape(-1)
    mats = np.zeros((2, 16)) if ibm is None else ibm.transpose(0, 2, 1).reshape(2, 16)
    mats = mats.astype(np.float32)
    blob = idx.tobytes() + pos.tobytes() + mats.tobytes()
    uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    child: dict[str, Any] = {"name": "Spine", "translation": [0.0, 0.0, 20.0]}
    if child_rotation:
        child["rotation"] = child_rotation
    skin: dict[str, Any] = {"joints": [2, 3]}
    if ibm is not None:
        skin["inverseBindMatrices"] = 2
    doc: dict[str, Any] = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "Armature", "children": [1, 2], **armature},
                  {"name": "Body", "mesh": 0, "skin": 0},
                  {"name": "Hips", "translation": HIPS, "children": [3]}, child],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0}]}],
        "skins": [skin],
        "buffers": [{"byteLength": len(blob), "uri": uri}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": idx.nbytes},
            {"buffer": 0, "byteOffset": idx.nbytes, "byteLength": pos.nbytes},
            {"buffer": 0, "byteOffset": idx.nbytes + pos.nbytes, "byteLength": mats.nbytes},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5125, "count": len(idx), "type": "SCALAR"},
            {"bufferView": 1, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
            {"bufferView": 2, "componentType": 5126, "count": 2, "type": "MAT4",
             **(ibm_accessor or {})},
        ],
    }
    return json.dumps(doc).encode()


def _joint_worlds(armature: dict[str, Any]) -> np.ndarray:
    """(2, 4, 4) rest world matrices of the two joints under ``armature``."""
    arm = _trs(armature)
    hips = arm @ _trs({"translation": HIPS})
    return np.stack([hips, hips @ _trs({"translation": [0.0, 0.0, 20.0]})])


@pytest.fixture(scope="module")
def figure() -> trimesh.Trimesh:
    """The procedural humanoid, Y-up in metres: the mesh as authored in its own space."""
    return samples.make("humanoid", segments=8).mesh


def _load(data: bytes) -> np.ndarray:
    return np.asarray(mesh_io.load_mesh(data, file_type="gltf", options=PipelineOptions()).vertices)


def test_mesh_stands_at_its_bind_pose_not_under_its_armature(figure: trimesh.Trimesh) -> None:
    """Inverse bind matrices that make every joint's J @ IBM the identity: viewers draw the
    mesh as authored (upright, 1.8 m); the armature's node transform would lay it on its
    back at 1/100 of the size."""
    ibm = np.linalg.inv(_joint_worlds(ARMATURE))
    data = _skinned_gltf(figure, ibm=ibm, armature=ARMATURE)
    verts = _load(data)
    assert np.allclose(np.ptp(verts, axis=0), np.ptp(figure.vertices, axis=0), rtol=1e-5)
    assert np.allclose(np.sort(verts, axis=0), np.sort(np.asarray(figure.vertices), axis=0),
                       atol=1e-5)
    by_node = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="gltf", force="mesh")
    lying = np.ptp(by_node.vertices, axis=0)
    assert lying.max() < 0.05 * np.ptp(figure.vertices, axis=0).max()  # the node's placement


def test_bind_matrix_is_the_root_joints_when_the_rest_pose_moved(figure: trimesh.Trimesh) -> None:
    """A rest pose with the child joint turned off its bind: the root's J @ IBM still stands
    the whole figure where it was bound."""
    ibm = np.linalg.inv(_joint_worlds(ARMATURE))
    data = _skinned_gltf(figure, ibm=ibm, armature=ARMATURE,
                         child_rotation=[0.0, 0.3826834, 0.0, 0.9238795])
    header = glb.read_json(data, "gltf")
    assert np.allclose(bind_pose.bind_matrix(header, data, "gltf", 0), np.eye(4), atol=1e-6)
    assert np.allclose(np.ptp(_load(data), axis=0), np.ptp(figure.vertices, axis=0), rtol=1e-5)


def test_node_placement_kept_when_it_is_the_bind(figure: trimesh.Trimesh) -> None:
    """When the mesh node's world matrix already is the bind matrix (most exports), loading
    is exactly trimesh's placement by the node."""
    joints = _joint_worlds(ARMATURE)
    mesh_world = _trs(ARMATURE)
    data = _skinned_gltf(figure, ibm=np.linalg.inv(joints) @ mesh_world, armature=ARMATURE)
    by_node = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="gltf", force="mesh")
    assert np.allclose(np.ptp(_load(data), axis=0), np.ptp(by_node.vertices, axis=0), rtol=1e-9)


@pytest.mark.parametrize("accessor", [{"type": "VEC4"}, {"componentType": 5123},
                                      {"count": 1}])
def test_unreadable_inverse_binds_fall_back_to_the_node(figure: trimesh.Trimesh,
                                                       accessor: dict[str, Any]) -> None:
    """A skin whose inverse bind matrices cannot be read places its mesh by the node."""
    ibm = np.linalg.inv(_joint_worlds(ARMATURE))
    data = _skinned_gltf(figure, ibm=ibm, armature=ARMATURE, ibm_accessor=accessor)
    header = glb.read_json(data, "gltf")
    assert bind_pose.bind_matrix(header, data, "gltf", 0) is None
    by_node = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="gltf", force="mesh")
    assert np.allclose(np.ptp(_load(data), axis=0), np.ptp(by_node.vertices, axis=0), rtol=1e-9)


def test_skin_without_inverse_binds_uses_the_joints_worlds(figure: trimesh.Trimesh) -> None:
    """No inverseBindMatrices means identities: the root joint's world matrix places it."""
    data = _skinned_gltf(figure, ibm=None, armature={})
    verts = _load(data)
    shift = np.asarray(HIPS)
    assert np.allclose(verts.min(0), np.asarray(figure.vertices).min(0) + shift, atol=1e-5)


def test_a_skinned_armature_export_is_rigged_as_a_standing_biped(figure: trimesh.Trimesh) -> None:
    """The whole pipeline on the armature export: a biped, as tall as the authored mesh."""
    ibm = np.linalg.inv(_joint_worlds(ARMATURE))
    data = _skinned_gltf(figure, ibm=ibm, armature=ARMATURE)
    res = run_pipeline(MeshSource(data, "gltf"), PipelineOptions(physics_preview=False))
    assert res.skeleton.classification == "biped"
    height = float(np.ptp(res.mesh.vertices @ res.mesh.up))
    assert height == pytest.approx(float(np.ptp(np.asarray(figure.vertices)[:, 1])), rel=1e-5)
