"""Fingers apart in the mesh but side by side in the silhouette get their own chains."""

from __future__ import annotations

import functools

import manifold3d
import numpy as np
import trimesh

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.biped_template import _wrist_behind_palm
from autoragdoll.pipeline.fingers import Finger, find
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import PipelineResult

FINGER_R = 0.009
# Palm down in T-pose, the thumb turned to +Z: the fingers spread across Z.
FINGERS = {"Index": 0.033, "Middle": 0.011, "Ring": -0.011, "Little": -0.033}
TIP_X = {"Index": 0.925, "Middle": 0.935, "Ring": 0.925, "Little": 0.905}


def _capsule(a: tuple[float, float, float], b: tuple[float, float, float],
             r: float) -> manifold3d.Manifold:
    s = manifold3d.Manifold.sphere(r, 16)
    return manifold3d.Manifold.batch_hull([s.translate(a), s.translate(b)])


def _hand(side: float) -> list[manifold3d.Manifold]:
    """A palm from the wrist (x = 0.72) to the knuckles (0.80), four fingers apart past it
    and a thumb turned to +Z; ``side`` is +1 (+X) or -1."""
    palm = manifold3d.Manifold.batch_hull([
        manifold3d.Manifold.sphere(0.018, 16).scale((1.0, 0.7, 1.0)).translate(
            (side * x, 1.42, z)) for x in (0.73, 0.795) for z in (-0.028, 0.028)])
    parts = [palm]
    for name, z in FINGERS.items():
        parts.append(_capsule((side * 0.79, 1.42, z), (side * TIP_X[name], 1.42, z), FINGER_R))
    parts.append(_capsule((side * 0.75, 1.42, 0.03), (side * 0.815, 1.42, 0.1), 0.011))
    return parts


@functools.cache
def _run(scheme: str = "standard") -> PipelineResult:
    base = samples.make("humanoid").mesh
    body = manifold3d.Manifold.batch_boolean(
        [manifold3d.Manifold(manifold3d.Mesh(np.asarray(base.vertices, np.float32),
                                             np.asarray(base.faces, np.uint32))),
         *_hand(1.0), *_hand(-1.0)], manifold3d.OpType.Add).to_mesh()
    tm = trimesh.Trimesh(np.asarray(body.vert_properties)[:, :3], np.asarray(body.tri_verts))
    return run_pipeline(MeshSource(tm.export(file_type="glb"), "glb"),
                        PipelineOptions(physics_preview=False, bone_names=scheme))


def _at(res: PipelineResult, role: str) -> np.ndarray:
    skel = res.skeleton
    return skel.positions[skel.names.index(skel.humanoid[role])]


def test_fingers_side_by_side_in_the_silhouette_get_chains_on_their_own_axes() -> None:
    """Each finger's three joints run out along its own capsule from the knuckles; the
    thumb, turned forward off the others, is the thumb; index to little follow the front."""
    res = _run()
    h = res.skeleton.humanoid
    fwd = np.asarray(res.skeleton.forward)
    for side in ("left", "right"):
        zs = []
        for name in FINGERS:
            roles = [f"{side}{name}{part}" for part in ("Proximal", "Intermediate", "Distal")]
            assert set(roles) <= set(h), sorted(h)
            pts = np.array([_at(res, r) for r in roles])
            sign = float(np.sign(pts[0, 0]))
            assert np.all(np.diff(sign * pts[:, 0]) > 0.005), (name, pts)  # out along it
            z = min(FINGERS.values(), key=lambda c: abs(pts[0, 2] - c))
            assert np.all(np.abs(pts[:, 2] - z) < 0.005), (name, pts)  # on its own line
            assert np.all(np.abs(pts[:, 1] - 1.42) < FINGER_R), (name, pts)
            # the first joint near the knuckles (the sample's own hand, a capsule of radius
            # 0.035 from x = 0.72 to 0.82, holds the fingers' roots)
            assert 0.8 < sign * pts[0, 0] < 0.87, (name, pts)
            zs.append(z)
        assert sorted(zs) == sorted(FINGERS.values())  # four different fingers
        assert np.all(np.diff(np.array(zs) * fwd[2]) < 0)  # index the most forward
        thumb = [_at(res, f"{side}Thumb{p}") for p in ("Metacarpal", "Proximal", "Distal")]
        assert all(t[2] > 0.04 for t in thumb[1:]), thumb  # along the thumb, turned to +Z
    assert res.skeleton.diagnostics["joints_inside"] == 1.0


def test_a_wrist_at_the_knuckles_moves_back_a_finger_length() -> None:
    """A wrist placed by the arm's narrowing at the knuckles (a robot's wrist ring) moves
    back along the forearm until it is the longest finger's length behind them; one far
    enough back stays; and it never moves behind the forearm's middle."""
    def finger(kind: str, z: float, length: float) -> Finger:
        x = np.array([0.80, 0.80 + 0.45 * length, 0.80 + 0.75 * length, 0.80 + length])
        return Finger(kind, np.stack([x, np.full(4, 1.4), np.full(4, z)], axis=1))

    hand = (finger("Index", 0.02, 0.08), finger("Middle", 0.0, 0.09),
            finger("Ring", -0.02, 0.08))
    elbow = np.array([0.5, 1.4, 0.0])
    moved = _wrist_behind_palm(np.array([0.79, 1.4, 0.0]), elbow, hand)
    np.testing.assert_allclose(moved, [0.71, 1.4, 0.0], atol=1e-12)
    kept = np.array([0.70, 1.4, 0.0])
    np.testing.assert_allclose(_wrist_behind_palm(kept, elbow, hand), kept)
    near_elbow = np.array([0.7, 1.4, 0.0])
    short = _wrist_behind_palm(np.array([0.79, 1.4, 0.0]), near_elbow, hand)
    np.testing.assert_allclose(short, [0.745, 1.4, 0.0], atol=1e-12)  # half of 0.09 back


def test_fingers_get_no_bodies_and_standard_names() -> None:
    res, mixamo = _run(), _run("mixamo")
    finger_joints = {res.skeleton.names.index(n) for r, n in res.skeleton.humanoid.items()
                     if any(f in r for f in FINGERS)}
    assert finger_joints and not finger_joints & {b.joint for b in res.ragdoll.bodies}
    hand = res.skeleton.names.index(res.skeleton.humanoid["leftHand"])
    assert hand in {b.joint for b in res.ragdoll.bodies}
    names = set(mixamo.skeleton.names)
    assert {"mixamorig:LeftHandIndex1", "mixamorig:LeftHandPinky3",
            "mixamorig:RightHandMiddle2"} <= names


def test_a_mitten_hand_gets_no_fingers() -> None:
    res = run_pipeline(samples.to_mesh(samples.make("humanoid")),
                       PipelineOptions(physics_preview=False))
    assert not any(b.endswith(("Proximal", "Intermediate", "Distal"))
                   for b in res.skeleton.humanoid)


def test_hands_that_are_no_hands_give_no_fingers() -> None:
    """A flat triangle, a tangle of random faces and a hand with no faces near it: ()."""
    forward, phalanges = np.array([0.0, 0.0, 1.0]), (0.45, 0.75)
    wrist, elbow, tip = np.zeros(3), np.array([-1.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])
    rng = np.random.default_rng(0)
    cases = [(np.zeros((3, 3)), np.array([[0, 1, 2]])),
             (rng.normal(size=(50, 3)), rng.integers(0, 50, (80, 3))),
             (rng.normal(size=(50, 3)) + 10.0, rng.integers(0, 50, (80, 3))),
             (rng.normal(size=(50, 3)), np.zeros((0, 3), np.int64))]
    for vertices, faces in cases:
        assert find(vertices, faces, wrist, elbow, tip, forward, phalanges) == ()
