"""Ragdoll stage: bodies fit their segments, never overlap except at joints, sane joints."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import ragdoll, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.ragdoll import assemble, physics, separate
from autoragdoll.pipeline.results import Body, ContactFriction, Mesh, Ragdoll, Skeleton, frozen_array

SAMPLES = ("humanoid", "quadruped", "octopus")
SHAPES = ("capsule", "ellipsoid", "box")
MAX_NONADJACENT_OVERLAP = 0.01
MIN_COVERAGE = 0.95
OVERLAP_SAMPLES = 6000


@cache
def _case(name: str, segments: int = 24) -> tuple[Mesh, Skeleton]:
    s = samples.make(name, segments=segments)
    return samples.to_mesh(s), samples.true_skeleton(s)


@cache
def _doll(name: str, shape: str, segments: int = 24) -> Ragdoll:
    mesh, skel = _case(name, segments)
    return ragdoll.run(mesh, skel, options=PipelineOptions(shape=shape))


def _body(shape: str, size: list[float], pos: list[float], quat: list[float] | None = None) -> Body:
    q = np.array(quat if quat is not None else [0.0, 0.0, 0.0, 1.0])
    return Body(name="b", joint=0, shape=shape, size=frozen_array(size, np.float64),
                position=frozen_array(pos, np.float64), rotation=frozen_array(q, np.float64),
                mass=1.0, inertia=frozen_array([1.0, 1.0, 1.0]), linear_damping=0.0,
                angular_damping=0.0, friction=ContactFriction(0.9, 0.0, 0.0))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("name", SAMPLES)
def test_one_body_per_segment_with_valid_frames(name: str, shape: str) -> None:
    mesh, skel = _case(name)
    doll = _doll(name, shape)
    assert sorted(b.joint for b in doll.bodies) == sorted(set(skel.vertex_joint.tolist()))
    for b in doll.bodies:
        q = np.asarray(b.rotation)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-9 and q[3] >= 0.0
        assert np.linalg.det(b.axes) == pytest.approx(1.0)
        assert np.all(np.asarray(b.size) > 0.0) and b.mass > 0.0 and np.all(np.asarray(b.inertia) > 0)
        lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        assert np.all(b.position >= lo) and np.all(b.position <= hi)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("name", SAMPLES)
def test_nonadjacent_bodies_do_not_overlap(name: str, shape: str) -> None:
    doll = _doll(name, shape)
    adjacent = ragdoll.adjacent_pairs(doll)
    n = len(doll.bodies)
    worst = max(
        ragdoll.overlap_ratio(doll.bodies[a], doll.bodies[b], samples=OVERLAP_SAMPLES)
        for a in range(n) for b in range(a + 1, n) if (a, b) not in adjacent
    )
    assert worst <= MAX_NONADJACENT_OVERLAP


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("name", SAMPLES)
def test_bodies_cover_the_rigged_vertices(name: str, shape: str) -> None:
    mesh, skel = _case(name)
    assert ragdoll.coverage(mesh, _doll(name, shape)) >= MIN_COVERAGE


@pytest.mark.parametrize("segments", [12, 40])
def test_coarse_and_fine_meshes_still_fit(segments: int) -> None:
    mesh, skel = _case("humanoid", segments)
    doll = _doll("humanoid", "capsule", segments)
    assert ragdoll.coverage(mesh, doll) >= MIN_COVERAGE
    assert doll.diagnostics["max_overlap_nonadjacent"] <= MAX_NONADJACENT_OVERLAP


def test_overlap_ratio_measures_shared_volume() -> None:
    a = _body("box", [1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    half = _body("box", [1.0, 1.0, 1.0], [1.0, 0.0, 0.0])
    far = _body("ellipsoid", [1.0, 0.5, 0.5], [5.0, 0.0, 0.0])
    inner = _body("sphere", [0.3], [0.2, 0.1, 0.0])
    assert ragdoll.overlap_ratio(a, half, samples=20000) == pytest.approx(0.5, abs=0.02)
    assert ragdoll.overlap_ratio(a, far, samples=5000) == 0.0
    assert ragdoll.overlap_ratio(a, inner, samples=5000) == 1.0


@pytest.mark.parametrize("shape,size", [("capsule", [0.2, 0.5]), ("ellipsoid", [0.3, 0.6, 0.2]),
                                        ("box", [0.3, 0.6, 0.2]), ("sphere", [0.4])])
def test_surface_level_volume_and_inertia_agree(shape: str, size: list[float]) -> None:
    s = np.array(size)
    solid = ragdoll.shape_of(shape)
    surface = solid.surface_points(s)
    assert np.allclose(solid.level(s, surface), 1.0, atol=1e-9)
    rng = np.random.default_rng(1)
    box = np.array([s[0], s[0] + s[1], s[0]]) if shape == "capsule" else np.broadcast_to(s, (3,))
    pts = (rng.random((200000, 3)) * 2 - 1) * box
    inside = pts[solid.level(s, pts) <= 1.0]
    assert solid.volume(s) == pytest.approx(len(inside) / len(pts) * 8 * np.prod(box), rel=0.02)
    mc = np.array([(inside[:, [1, 2]] ** 2).sum(1).mean(), (inside[:, [0, 2]] ** 2).sum(1).mean(),
                   (inside[:, [0, 1]] ** 2).sum(1).mean()])
    assert np.allclose(solid.principal_inertia(s, 1.0), mc, rtol=0.03)
    inner = solid.sample_inside(s, 5000, rng)
    assert np.all(solid.level(s, inner) <= 1.0 + 1e-9)
    assert np.all(np.linalg.norm(surface, axis=1) <= solid.radius(s) + 1e-9)
    assert np.linalg.norm(surface, axis=1).max() == pytest.approx(solid.radius(s), rel=0.01)


@pytest.mark.parametrize("shape,size", [("capsule", [0.2, 0.5]), ("ellipsoid", [0.3, 0.6, 0.2]),
                                        ("box", [0.3, 0.6, 0.2]), ("sphere", [0.4])])
def test_lattice_volume_samples_fill_the_body_evenly(shape: str, size: list[float]) -> None:
    s = np.array(size)
    solid = ragdoll.shape_of(shape)
    pts = solid.place(s, solid.lattice_draws(1024))
    assert pts.shape == (1024, 3)
    assert np.all(solid.level(s, pts) <= 1.0 + 1e-12)
    assert np.array_equal(pts, solid.place(s, solid.lattice_draws(1024)))  # fixed
    # centred, with the solid's second moments (its unit-mass inertia) within 1.5%
    assert np.abs(pts.mean(axis=0)).max() < 0.01 * solid.radius(s)
    moments = np.array([(pts[:, [1, 2]] ** 2).sum(1).mean(), (pts[:, [0, 2]] ** 2).sum(1).mean(),
                        (pts[:, [0, 1]] ** 2).sum(1).mean()])
    assert np.allclose(moments, solid.principal_inertia(s, 1.0), rtol=0.015)


def test_lattice_overlap_share_is_closer_than_random_samples() -> None:
    # a unit ball and a box covering its part beyond 0.25 along a turning direction: the
    # share is the cap's volume (pi (1 - d)^2 (2 + d) / 3, d = 0.25) over the ball's
    from autoragdoll.pipeline.ragdoll.fit import PAIR_SAMPLES, Fit, overlap
    ball = Fit(ragdoll.shape_of("sphere"), np.eye(3), np.zeros(3), np.ones(1), np.ones(1))
    exact = 0.75**2 * 2.25 / 4.0
    rng = np.random.default_rng(3)
    lattice, random = [], []
    for turn in Rotation.random(24, random_state=5).as_matrix():
        box = Fit(ragdoll.shape_of("box"), turn, turn @ [1.25, 0.0, 0.0], np.ones(3), np.ones(3))
        lattice.append(overlap(ball, box) - exact)
        pts = ball.shape.sample_inside(ball.size, PAIR_SAMPLES, rng)
        random.append(float(box.inside(pts).mean()) - exact)
    assert np.sqrt(np.mean(np.square(lattice))) < 0.7 * np.sqrt(np.mean(np.square(random)))
    assert np.abs(lattice).max() < np.abs(random).max()


def test_mass_follows_density_or_total_mass() -> None:
    mesh, skel = _case("humanoid")
    default = _doll("humanoid", "capsule")
    light = ragdoll.run(mesh, skel, options=PipelineOptions(density=500.0))
    fixed = ragdoll.run(mesh, skel, options=PipelineOptions(total_mass=70.0))
    m0 = np.array([b.mass for b in default.bodies])
    heavy = ragdoll.run(mesh, skel, options=PipelineOptions(density=1000.0))
    assert np.allclose([b.mass for b in light.bodies], [b.mass / 2.0 for b in heavy.bodies])
    assert sum(b.mass for b in fixed.bodies) == pytest.approx(70.0)
    # Default: water density times the mesh's own volume (~90 kg for this 1.75 m figure),
    # split over the bodies in proportion to what a uniform density would give them.
    assert m0.sum() == pytest.approx(1000.0 * samples.make("humanoid").mesh.volume, rel=0.01)
    assert np.allclose(m0 / m0.sum(), [b.mass / sum(h.mass for h in heavy.bodies)
                                       for b in heavy.bodies])
    for b in default.bodies:
        assert np.allclose(b.inertia, ragdoll.shape_of(b.shape).principal_inertia(b.size, b.mass))


def test_small_bodies_are_damped_more() -> None:
    doll = _doll("octopus", "capsule")
    length = np.array([ragdoll.support_radius(b) for b in doll.bodies])
    ang = np.array([b.angular_damping for b in doll.bodies])
    lin = np.array([b.linear_damping for b in doll.bodies])
    assert np.all((ang >= 0) & (ang < 1) & (lin >= 0) & (lin < 1))
    assert ang[np.argmin(length)] > ang[np.argmax(length)]
    lengths = np.geomspace(0.001, 100.0, 30)
    values = np.array([ragdoll.damping(x) for x in lengths])
    assert np.all(np.diff(values, axis=0) <= 0.0) and values[0, 1] > 0.9 and values[-1, 1] < 0.5
    # Unclamped, the angular rate times the body's time constant sqrt(L/g) is one fixed gain:
    # every body swings with the same damping ratio.
    free = values[:, 1] < physics.MAX_DAMPING
    gain = -np.log(1.0 - values[free, 1]) * np.sqrt(lengths[free] / ragdoll.GRAVITY)
    assert free.sum() > 5 and np.allclose(gain, gain[0])


@pytest.mark.parametrize("name", SAMPLES)
def test_constraints_join_the_body_tree_at_joints(name: str) -> None:
    _, skel = _case(name)
    doll = _doll(name, "capsule")
    children = [c.child for c in doll.constraints]
    assert sorted(children + [doll.root]) == list(range(len(doll.bodies)))
    assert set(doll.disabled_collisions) == ragdoll.adjacent_pairs(doll)
    for c in doll.constraints:
        child = doll.bodies[c.child]
        assert np.allclose(c.pivot, skel.positions[child.joint])
        assert np.linalg.norm(c.twist_axis) == pytest.approx(1.0)
        assert np.dot(c.twist_axis, child.position - c.pivot) > 0.0
        s1, s2 = ragdoll.swing_axes(child.axes, c.twist_axis)
        assert np.allclose(c.swing_axis1, s1) and np.allclose(c.swing_axis2, s2)
        frame = np.stack([c.twist_axis, c.swing_axis1, c.swing_axis2])
        assert np.allclose(frame @ frame.T, np.eye(3), atol=1e-9)
        for span in (c.swing_span1, c.swing_span2):
            assert assemble.SWING_MIN <= span <= assemble.SWING_MAX
        assert c.twist_span == pytest.approx(math.radians(45.0))


def test_joint_without_vertices_links_child_to_nearest_ancestor_body() -> None:
    mesh, skel = _case("humanoid")
    elbow, shoulder = skel.names.index("elbow_l"), skel.names.index("shoulder_l")
    vj = np.where(skel.vertex_joint == elbow, shoulder, skel.vertex_joint)
    skel2 = Skeleton(names=skel.names, parents=skel.parents, positions=skel.positions, root=0,
                     vertex_joint=frozen_array(vj, np.int64), up=skel.up)
    doll = ragdoll.run(mesh, skel2, options=PipelineOptions())
    body = {b.joint: i for i, b in enumerate(doll.bodies)}
    assert elbow not in body
    wrist = skel.names.index("wrist_l")
    link = next(c for c in doll.constraints if c.child == body[wrist])
    assert link.parent == body[shoulder]
    assert np.allclose(link.pivot, skel.positions[wrist])


def test_rotation_is_deterministic_and_right_handed() -> None:
    mesh, skel = _case("quadruped")
    a = ragdoll.run(mesh, skel, options=PipelineOptions(seed=3))
    b = ragdoll.run(mesh, skel, options=PipelineOptions(seed=3))
    for x, y in zip(a.bodies, b.bodies, strict=True):
        assert np.array_equal(x.rotation, y.rotation) and np.array_equal(x.size, y.size)
        r = Rotation.from_quat(x.rotation).as_matrix()
        assert np.allclose(np.cross(r[:, 0], r[:, 1]), r[:, 2])


def test_regrowth_wins_back_coverage_and_keeps_bodies_apart(monkeypatch: pytest.MonkeyPatch) -> None:
    s = samples.make("akimbo")
    mesh, skel = samples.to_mesh(s), samples.true_skeleton(s)
    monkeypatch.setattr(separate, "MAX_WELDS", 0)  # no weld may stand in for the regrowth
    doll = ragdoll.run(mesh, skel, options=PipelineOptions())
    with monkeypatch.context() as m:
        m.setattr(separate, "_regrow", lambda *args: None)
        cut = ragdoll.run(mesh, skel, options=PipelineOptions())
    assert ragdoll.coverage(mesh, doll) > ragdoll.coverage(mesh, cut)
    adjacent = ragdoll.adjacent_pairs(doll)
    n = len(doll.bodies)
    worst = max(ragdoll.overlap_ratio(doll.bodies[a], doll.bodies[b], samples=2000)
                for a in range(n) for b in range(a + 1, n) if (a, b) not in adjacent)
    assert worst <= 0.01


@pytest.mark.parametrize("name", SAMPLES)
def test_the_result_carries_its_physics(name: str) -> None:
    """Gravity, friction and the vertical span are the ragdoll's own, consistent with its bodies."""
    doll = _doll(name, "capsule")
    assert doll.gravity == physics.GRAVITY
    up = np.asarray(doll.up)
    low = min(float(b.position @ up) - ragdoll.shape_of(b.shape).support(b.size, b.axes.T @ up)
              for b in doll.bodies)
    high = max(float(b.position @ up) + ragdoll.shape_of(b.shape).support(b.size, b.axes.T @ up)
               for b in doll.bodies)
    assert doll.vertical_span == pytest.approx((low, high))
    height = high - low
    assert doll.friction.torsional == pytest.approx(physics.TORSIONAL_FRICTION_SHARE * height)
    for b in doll.bodies:
        assert b.friction.sliding == doll.friction.sliding
        assert b.friction.rolling >= doll.friction.rolling
        assert b.friction.torsional >= doll.friction.torsional
    masses = {i: b.mass for i, b in enumerate(doll.bodies)}
    for c in doll.constraints:
        # the child side's gravity torque about the pivot, a tenth of it as friction
        below, grew = {c.child}, True
        while grew:
            grew = False
            for k in doll.constraints:
                if k.parent in below and k.child not in below:
                    below.add(k.child)
                    grew = True
        torque = physics.GRAVITY * sum(masses[k] * np.linalg.norm(doll.bodies[k].position - c.pivot)
                                       for k in below)
        assert c.friction_torque == pytest.approx(physics.JOINT_FRICTION_SHARE * torque)
        assert c.friction_torque > 0.0


def test_unknown_shape_kind_is_named() -> None:
    with pytest.raises(ValueError, match="ellipsoid, capsule, box, sphere"):
        ragdoll.shape_of("cylinder")
