"""Bone-heat skin weights: partition of unity, smoothness, visibility, props, components."""

from __future__ import annotations

from dataclasses import replace

import manifold3d
import numpy as np
import pytest
import trimesh

from autoragdoll.pipeline import geometry, samples, skinning
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Mesh, Skeleton, SkinWeights, frozen_array

OPTIONS = PipelineOptions()
SHORT_EDGE = 0.02  # m: edges this short must not carry a weight jump above MAX_JUMP
MAX_JUMP = 0.45  # the octopus has creases between close arm roots where visibility flips


def _dense(skin: SkinWeights, n_joints: int) -> np.ndarray:
    n = len(skin.weights)
    out = np.zeros((n, n_joints))
    np.add.at(out, (np.repeat(np.arange(n), skin.joints.shape[1]), skin.joints.ravel()),
              skin.weights.ravel())
    return out


@pytest.fixture(scope="module", params=samples.NAMES)
def rig(request: pytest.FixtureRequest) -> tuple[samples.Sample, Mesh, Skeleton, SkinWeights]:
    sample = samples.make(request.param)
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    return sample, mesh, skel, skinning.run(mesh, skel, options=OPTIONS)


@pytest.fixture(scope="module")
def humanoid() -> tuple[samples.Sample, Mesh, Skeleton, np.ndarray]:
    sample = samples.make("humanoid")
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    skin = skinning.run(mesh, skel, options=OPTIONS)
    return sample, mesh, skel, _dense(skin, len(skel.names))


def test_partition_of_unity(rig: tuple[samples.Sample, Mesh, Skeleton, SkinWeights]) -> None:
    _, mesh, skel, skin = rig
    n = len(mesh.vertices)
    assert skin.joints.shape == (n, 4) and skin.weights.shape == (n, 4)
    assert np.isfinite(skin.weights).all()
    assert (skin.weights >= 0.0).all()
    np.testing.assert_allclose(skin.weights.sum(axis=1), 1.0, atol=1e-12)
    has_child = np.isin(np.arange(len(skel.names)), skel.parents)
    used = skin.joints[skin.weights > 0]
    assert has_child[used].all(), "leaf joints must drive nothing"
    assert (skin.joints[skin.weights == 0] == 0).all(), "unused slots are joint 0"


def test_joint_blends_are_smooth(rig: tuple[samples.Sample, Mesh, Skeleton, SkinWeights]) -> None:
    sample, mesh, skel, skin = rig
    edges = np.asarray(sample.mesh.edges_unique)
    length = np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1)
    short = edges[length < SHORT_EDGE]
    dense = _dense(skin, len(skel.names))
    jump = np.abs(dense[short[:, 0]] - dense[short[:, 1]]).max()
    hard = np.zeros_like(dense)
    hard[np.arange(len(dense)), skel.vertex_joint] = 1.0
    hard_jump = np.abs(hard[short[:, 0]] - hard[short[:, 1]]).max()
    assert hard_jump > 0.9, "the nearest-bone labels must jump for this check to mean anything"
    assert jump < MAX_JUMP


def test_weights_blend_across_elbow(humanoid: tuple) -> None:
    sample, mesh, skel, dense = humanoid
    elbow = np.asarray(sample.joints["elbow_l"])
    near = np.linalg.norm(mesh.vertices - elbow, axis=1) < 0.06
    upper, lower = skel.names.index("shoulder_l"), skel.names.index("elbow_l")
    assert near.sum() > 10
    share = dense[near][:, lower] / (dense[near][:, upper] + dense[near][:, lower])
    assert (share > 0.1).all() and (share < 0.95).all(), "both bones weigh in at the joint"
    x = mesh.vertices[near][:, 0]
    assert np.corrcoef(x, share)[0, 1] > 0.5, "the forearm's share grows along the arm"


def test_far_limbs_get_no_weight(humanoid: tuple) -> None:
    _, mesh, skel, dense = humanoid
    v = mesh.vertices
    arm = [i for i, n in enumerate(skel.names) if n.split("_")[0] in ("shoulder", "elbow", "wrist")]
    legs = [i for i, n in enumerate(skel.names) if n.split("_")[0] in ("hip", "knee", "ankle")]
    right = [i for i, n in enumerate(skel.names) if n.endswith("_r")]
    leg_vertices = v[:, 1] < 0.6
    left_hand = v[:, 0] > 0.70
    assert leg_vertices.sum() > 50 and left_hand.sum() > 20
    assert dense[leg_vertices][:, arm].max() == 0.0
    assert dense[left_hand][:, right + legs].max() == 0.0
    assert dense[left_hand][:, skel.names.index("wrist_l")].mean() > 0.5


def _capsule(a: tuple[float, float, float], b: tuple[float, float, float], r: float
             ) -> manifold3d.Manifold:
    s = manifold3d.Manifold.sphere(r, 32)
    return manifold3d.Manifold.batch_hull([s.translate(a), s.translate(b)])


def _mesh_of(tm: trimesh.Trimesh, rig_mask: np.ndarray | None = None) -> Mesh:
    n = len(tm.vertices)
    labels = trimesh.graph.connected_component_labels(tm.edges_unique, node_count=n)
    return Mesh(
        vertices=frozen_array(tm.vertices, np.float64), faces=frozen_array(tm.faces, np.int64),
        normals=frozen_array(tm.vertex_normals, np.float64), uv=None, color=None,
        component=frozen_array(labels, np.int64),
        rig_mask=frozen_array(np.ones(n, bool) if rig_mask is None else rig_mask, np.bool_),
        up=frozen_array([0.0, 1.0, 0.0], np.float64), watertight=bool(tm.is_watertight))


def _skeleton(names: list[str], parents: list[int], pos: list[tuple[float, float, float]],
              n: int) -> Skeleton:
    return Skeleton(names=tuple(names), parents=frozen_array(parents, np.int64),
                    positions=frozen_array(pos, np.float64), root=0,
                    vertex_joint=frozen_array(np.zeros(n), np.int64),
                    up=frozen_array([0.0, 1.0, 0.0], np.float64))


def test_bone_seen_only_through_the_gap_gives_no_weight() -> None:
    """Two prongs of a fork: the right prong's bone runs close to the gap, nearer to part of
    the left prong's inner side than the left bone is, but hidden behind the right prong's
    surface. Those vertices keep their own bone; the right bone reaches the left prong only
    by diffusing round the base, fading with height."""
    solid = manifold3d.Manifold.batch_boolean([
        _capsule((-0.1, 0.0, 0.0), (-0.1, 0.6, 0.0), 0.08),
        _capsule((0.1, 0.0, 0.0), (0.1, 0.6, 0.0), 0.08),
        _capsule((-0.1, 0.0, 0.0), (0.1, 0.0, 0.0), 0.08),
    ], manifold3d.OpType.Add).to_mesh()
    tm = trimesh.Trimesh(np.asarray(solid.vert_properties)[:, :3], np.asarray(solid.tri_verts),
                         process=False).subdivide_to_size(0.03)
    mesh = _mesh_of(tm)
    skel = _skeleton(["base", "l0", "l1", "r0", "r1"], [-1, 0, 1, 0, 3],
                     [(0, 0, 0), (-0.1, 0.05, 0), (-0.1, 0.6, 0), (0.03, 0.05, 0), (0.03, 0.6, 0)],
                     len(tm.vertices))
    dense = _dense(skinning.run(mesh, skel, options=OPTIONS), 5)
    v = mesh.vertices
    d_left, _ = geometry.segment_distances(v, skel.positions[[1]], skel.positions[[2]])
    d_right, _ = geometry.segment_distances(v, skel.positions[[3]], skel.positions[[4]])
    fooled = (v[:, 0] < -0.01) & (v[:, 1] > 0.25) & (d_right[:, 0] < d_left[:, 0])
    assert fooled.sum() > 50, "many left-prong vertices are nearer the right bone"
    assert dense[fooled][:, 3].max() < 0.1
    assert dense[fooled][:, 1].min() > 0.8
    high = (v[:, 0] < -0.01) & (v[:, 1] > 0.5)
    assert dense[high][:, 3].max() < 0.02


def _with_extra(sample: samples.Sample, extra: trimesh.Trimesh, rigged: bool) -> tuple[Mesh, int]:
    body = sample.mesh
    tm = trimesh.util.concatenate([body, extra])
    mask = np.ones(len(tm.vertices), bool)
    mask[len(body.vertices):] = rigged
    return _mesh_of(tm, mask), len(body.vertices)


def test_props_follow_their_nearest_bone_rigidly() -> None:
    sample = samples.make("humanoid")
    sword = trimesh.creation.box(extents=(0.3, 0.02, 0.02))
    sword.apply_translation((1.0, 1.42, 0.0))  # just past the left hand's tip
    mesh, n_body = _with_extra(sample, sword, rigged=False)
    skel = samples.true_skeleton(sample)
    skel = replace(skel, vertex_joint=frozen_array(
        np.concatenate([skel.vertex_joint, np.zeros(len(sword.vertices), np.int64)]), np.int64))
    skin = skinning.run(mesh, skel, options=OPTIONS)
    prop = slice(n_body, None)
    np.testing.assert_array_equal(skin.weights[prop, 0], 1.0)
    assert (skin.joints[prop, 0] == skel.names.index("wrist_l")).all()


def test_blind_component_uses_nearest_bone() -> None:
    """A rigged body that no bone reaches inside still gets finite, unit-sum weights."""
    sample = samples.make("humanoid")
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    ball.apply_translation((0.59, 1.42, 0.15))  # in front of the left forearm, apart
    mesh, n_body = _with_extra(sample, ball, rigged=True)
    base = samples.true_skeleton(sample)
    skel = replace(base, vertex_joint=frozen_array(np.zeros(len(mesh.vertices)), np.int64))
    skin = skinning.run(mesh, skel, options=OPTIONS)
    ball_w = _dense(skin, len(skel.names))[n_body:]
    assert np.isfinite(ball_w).all()
    np.testing.assert_allclose(ball_w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(ball_w[:, skel.names.index("elbow_l")], 1.0, atol=1e-9)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_max_influences_is_respected(k: int) -> None:
    sample = samples.make("quadruped")
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    skin = skinning.run(mesh, skel, options=PipelineOptions(max_influences=k))
    assert ((skin.weights > 0).sum(axis=1) <= k).all()
    np.testing.assert_allclose(skin.weights.sum(axis=1), 1.0, atol=1e-12)


def test_deterministic_and_single_joint() -> None:
    sample = samples.make("octopus")
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    a, b = skinning.run(mesh, skel, options=OPTIONS), skinning.run(mesh, skel, options=OPTIONS)
    np.testing.assert_array_equal(a.joints, b.joints)
    np.testing.assert_array_equal(a.weights, b.weights)
    lone = _skeleton(["root"], [-1], [(0.0, 0.3, 0.0)], len(mesh.vertices))
    one = skinning.run(mesh, lone, options=OPTIONS)
    np.testing.assert_array_equal(one.weights[:, 0], 1.0)
    np.testing.assert_array_equal(one.joints, 0)


def test_two_level_solve_stays_close_to_the_exact_one(monkeypatch: pytest.MonkeyPatch) -> None:
    """Large bodies use the two-grid solve: its weights match the exact solve's closely."""
    sample = samples.make("humanoid", segments=60)
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    assert len(mesh.vertices) > 20_000
    exact = _dense(skinning.run(mesh, skel, options=OPTIONS), len(skel.names))
    monkeypatch.setattr(skinning, "EXACT_MAX_VERTICES", 1000)
    approx = _dense(skinning.run(mesh, skel, options=OPTIONS), len(skel.names))
    moved = 0.5 * np.abs(approx - exact).sum(axis=1)  # weight share that changed joint
    assert moved.mean() < 0.005 and np.quantile(moved, 0.99) < 0.03
    assert np.allclose(approx.sum(axis=1), 1.0)
    assert (approx.argmax(axis=1) == exact.argmax(axis=1)).mean() > 0.99
    again = _dense(skinning.run(mesh, skel, options=OPTIONS), len(skel.names))
    np.testing.assert_array_equal(again, approx)


def test_singular_coarse_matrix_falls_back_to_the_exact_solve(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A coarse matrix that cannot be factored leaves the body to the exact solve."""
    sample = samples.make("humanoid")
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    exact = skinning.run(mesh, skel, options=OPTIONS)
    factor, calls = skinning._factor, []

    def coarse_fails(matrix: object) -> object:
        calls.append(matrix)
        if len(calls) == 1:
            raise RuntimeError("Factor is exactly singular")
        return factor(matrix)

    monkeypatch.setattr(skinning, "EXACT_MAX_VERTICES", 100)
    monkeypatch.setattr(skinning, "_factor", coarse_fails)
    fallback = skinning.run(mesh, skel, options=OPTIONS)
    assert len(calls) == 2
    np.testing.assert_array_equal(fallback.joints, exact.joints)
    np.testing.assert_array_equal(fallback.weights, exact.weights)


def test_a_vertex_with_no_neighbour_and_no_bone_in_sight_takes_the_nearest_bone() -> None:
    """A faceless vertex of the body, just outside the chest (every bone behind the
    surface), has neither heat nor neighbours: it uses plain nearest-bone heat instead of
    making the system singular."""
    sample = samples.make("humanoid")
    mesh, skel = samples.to_mesh(sample), samples.true_skeleton(sample)
    chest = np.asarray(skel.positions)[skel.names.index("chest")]
    v = np.asarray(mesh.vertices)
    k = int(np.argmin(np.linalg.norm(v - (chest + [0.0, 0.0, -1.0]), axis=1)))  # the back
    extra = v[k] + 0.02 * np.asarray(mesh.normals)[k]
    lone = replace(
        mesh,
        vertices=frozen_array(np.vstack([v, extra])),
        normals=frozen_array(np.vstack([mesh.normals, mesh.normals[k]])),
        component=frozen_array(np.append(mesh.component, mesh.component[k]), np.int64),
        rig_mask=frozen_array(np.append(mesh.rig_mask, True), bool),
    )
    skel = replace(skel, vertex_joint=frozen_array(np.zeros(len(v) + 1), np.int64))
    skin = skinning.run(lone, skel, options=OPTIONS)
    w = _dense(skin, len(skel.names))
    assert np.isfinite(w).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)
    a, b = (np.asarray(skel.positions)[skel.bones[:, c]] for c in (0, 1))
    t = np.clip(np.einsum("ij,ij->i", extra - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
    nearest = int(skel.bones[np.argmin(np.linalg.norm(a + t[:, None] * (b - a) - extra, axis=1)), 0])
    assert w[-1, nearest] == pytest.approx(1.0, abs=1e-9)


def test_a_sliver_angle_weighs_at_most_cot_max() -> None:
    """A near-zero angle's cotangent (here about 1e9) is clamped to COT_MAX; the other
    angles keep their cotangents."""
    verts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1e-9, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    stiffness, _ = skinning.cotangent_stiffness(verts, faces)
    off = -stiffness.toarray()
    np.fill_diagonal(off, 0.0)
    assert off.max() <= 0.5 * skinning.COT_MAX * (1 + 1e-12)
    assert off[1, 2] == pytest.approx(0.5 * skinning.COT_MAX)  # the edge facing the sliver angle
    assert off[0, 3] == pytest.approx(0.5)  # the right isosceles face: cot 45 degrees = 1, halved
