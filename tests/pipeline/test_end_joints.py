"""Chain tips: dropped from the written rig by default, kept with ``end_joints``; upright
single chains rooted at their base."""

from __future__ import annotations

import functools
import json

import manifold3d
import numpy as np
import pygltflib
import pytest
import trimesh

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.end_joints import tip_joints
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import PipelineResult
from tests.pipeline.skeleton_checks import children, leaves


@functools.cache
def _figure(name: str, end_joints: bool) -> PipelineResult:
    return run_pipeline(samples.to_mesh(samples.make(name)),
                        PipelineOptions(end_joints=end_joints, physics_preview=False))


def _stalk(points: list[tuple[float, float, float]], r: float) -> bytes:
    """GLB of a chain of capsules through ``points`` (radius ``r``)."""
    s = manifold3d.Manifold.sphere(r, 24)
    parts = [manifold3d.Manifold.batch_hull([s.translate(a), s.translate(b)])
             for a, b in zip(points, points[1:], strict=False)]
    m = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add).refine_to_length(
        r / 2).to_mesh()
    tm = trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts))
    return bytes(tm.export(file_type="glb"))


@pytest.mark.parametrize("name", ["humanoid", "quadruped", "octopus"])
def test_default_rig_has_no_tip_joints(name: str) -> None:
    res = _figure(name, False)
    skel, doll = res.skeleton, res.ragdoll
    assert len(tip_joints(skel)) == 0
    driving = set(np.unique(skel.vertex_joint).tolist()) | {b.joint for b in doll.bodies}
    roles = {skel.names.index(v) for v in skel.quadruped.values()}  # a quadruped's toes
    assert set(leaves(skel)) <= driving | roles  # every leaf moves mesh or a body, or has a role
    toes = [skel.names[j] for j in leaves(skel) if skel.names[j].endswith("_toe")]
    assert len(toes) == (4 if name == "quadruped" else 0) and set(toes) <= set(skel.quadruped)
    assert not any(n.endswith("_end") for n in skel.names)
    assert all(v in skel.names for v in (*skel.humanoid.values(), *skel.quadruped.values()))
    assert skel.diagnostics["joints"] == len(skel.names)


@pytest.mark.parametrize("name", ["humanoid", "quadruped", "octopus"])
def test_end_joints_option_keeps_the_tips_and_changes_nothing_else(name: str) -> None:
    short, full = _figure(name, False), _figure(name, True)
    tips = tip_joints(full.skeleton)
    toes = [n for n in full.skeleton.names if n.endswith("_toe")]  # a quadruped's ground contacts
    assert len(tips) == len(leaves(full.skeleton)) - len(toes) >= 2  # every chain had its tip
    assert len(full.skeleton.names) == len(short.skeleton.names) + len(tips)
    assert short.skeleton.diagnostics["end_joints_dropped"] == len(tips)
    where = {n: i for i, n in enumerate(full.skeleton.names)}
    idx = np.array([where[n] for n in short.skeleton.names])
    np.testing.assert_array_equal(full.skeleton.positions[idx], short.skeleton.positions)
    parent_names = [None if p < 0 else short.skeleton.names[p] for p in short.skeleton.parents]
    assert parent_names == [None if p < 0 else full.skeleton.names[p]
                            for p in full.skeleton.parents[idx]]
    # The same weights on the same joints, and the same bodies on the same bones.
    sj, fj = short.skin.joints, full.skin.joints
    np.testing.assert_array_equal(short.skin.weights, full.skin.weights)
    used = short.skin.weights > 0
    np.testing.assert_array_equal(idx[sj[used]], fj[used])
    assert [full.skeleton.names[b.joint] for b in full.ragdoll.bodies] == \
        [short.skeleton.names[b.joint] for b in short.ragdoll.bodies]


def test_glb_skin_matches_the_written_skeleton() -> None:
    res = _figure("humanoid", False)
    g = pygltflib.GLTF2.load_from_bytes(res.artifacts["rigged.glb"])
    (skin,) = g.skins
    assert [g.nodes[j].name for j in skin.joints] == list(res.skeleton.names)
    doc = json.loads(res.artifacts["skeleton.json"])
    assert [j["name"] for j in doc["joints"]] == list(res.skeleton.names)


@pytest.mark.parametrize(("scale", "tilt"), [(1.0, 0.0), (0.01, 0.0), (1.0, 20.0)])
def test_upright_chain_is_rooted_at_its_base(scale: float, tilt: float) -> None:
    t = np.deg2rad(tilt)
    lean = (np.sin(t), np.cos(t), 0.0)
    pts = [tuple(scale * k * np.array(lean)) for k in (0.0, 1.0, 2.0)]
    pts[2] = (pts[2][0] + 0.3 * scale, pts[2][1], 0.0)  # a bend near the top
    res = run_pipeline(MeshSource(_stalk(pts, 0.15 * scale), "glb"),
                       PipelineOptions(physics_preview=False))
    skel = res.skeleton
    h = skel.positions @ skel.up
    assert skel.classification == "other"
    assert h[skel.root] == h.min()
    assert h[skel.root] - res.mesh.vertices[:, 1].min() < 0.3 * scale  # at the foot
    assert len(children(skel)[skel.root]) == 1  # one chain up from the base
    assert len(skel.names) >= 2 and len(leaves(skel)) == 1


def test_lying_chain_keeps_a_central_root() -> None:
    pts = [(0.0, 0.15, 0.0), (1.0, 0.15, 0.0), (2.0, 0.15, 0.3)]
    res = run_pipeline(MeshSource(_stalk(pts, 0.15), "glb"),
                       PipelineOptions(physics_preview=False))
    skel = res.skeleton
    x = res.mesh.vertices[:, 0]
    middle = 0.5 * (x.min() + x.max())
    assert abs(skel.positions[skel.root, 0] - middle) < 0.1 * np.ptp(x)  # not at an end
