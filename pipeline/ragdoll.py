"""Ragdoll stage: one rigid body per skeleton segment, cone-twist joints between them.

Bodies are fitted to their segment's vertices in a PCA (or bone-aligned) frame. A segment
that is no rigid part of its own (too few points, swallowed by another body, or so short
that its parent and child bodies overlap) is merged into its parent's body. Non-adjacent
bodies are then shrunk away from each other, cutting whichever of a pair uncovers fewer
vertices, until they are separated, except that two overlapping bodies whose separation would
strip much of the mesh between them are welded (a fixed constraint) instead; masses and
inertias follow from shape volume and density, damping from body size, joint limits from
the bodies' geometry around each pivot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import (
    F64,
    I64,
    Body,
    Constraint,
    LoopConstraint,
    Mesh,
    Ragdoll,
    Skeleton,
    frozen_array,
)

# Fitting: share of a segment's vertices the fitted body contains; percentile of the extent.
FIT_QUANTILE = 0.9
# Coverage repair target: share of a segment's vertices that must lie in some body.
COVER_QUANTILE = 0.95
EXTENT_PERCENTILE = 1.0
# A limb keeps its bone-aligned frame unless the PCA frame is this much smaller in volume.
LIMB_FRAME_SLACK = 1.15
# Coverage counts a vertex inside a body grown (scaled about its centre) by this share.
COVERAGE_GROW = 0.05
# Non-adjacent bodies end separated: each one's surface lies outside the other grown by this.
SEPARATION_GAP = 0.03
# Adjacent bodies may overlap near the joint (their collisions are off), but at most this share
# of the smaller one (a body more inside its neighbour than ADJACENT_SWALLOW is merged).
ADJACENT_OVERLAP_LIMIT = 0.9
# Each shrink step cuts this share of the extent facing the other body.
SHRINK_STEP = 0.05
# A body never shrinks below this share of its fitted extent along any axis.
MIN_EXTENT_SHARE = 0.2
# Ways to cut a body (see _cut); separation makes whichever uncovers fewest points.
CUT_MODES = ("mixed", "axial", "radial")
MAX_SHRINK_ROUNDS = 200
# Digits kept of unit-frame coordinates (see _UnitFrame).
UNIT_DIGITS = 12
# Welding (see _separate_or_weld): a pair is fused when separating it would leave more than
# this share of the rigged vertices uncovered between the two; at most MAX_WELDS welds.
WELD_UNCOVERED_SHARE = 0.01
MAX_WELDS = 4
# A body with more than this share of its volume inside a body it is not jointed to (or,
# for a jointed pair, more than ADJACENT_SWALLOW) is merged into its parent's body, as are
# segments with fewer than MIN_BODY_POINTS fitting points: they are no rigid part of their own.
MERGE_OVERLAP = 0.3
ADJACENT_SWALLOW = 0.9
MIN_BODY_POINTS = 24
MAX_MERGE_ROUNDS = 12
# A body whose parent and child bodies overlap by more than this share is too short to be a
# body: it merges into its parent, so the two become jointed.
BRIDGE_OVERLAP = 0.05
SURFACE_SAMPLES = 700
# Area-uniform samples of the rigged surface that bodies are fitted to with the vertices
# (long triangles of coarse meshes have no vertices along their length).
FIT_SURFACE_SAMPLES = 20000
OVERLAP_SAMPLES = 4096
# A limb's core: points within this many mid-bone radii of its bone (drops stray labels).
CORE_RADIUS_FACTOR = 1.15
MIN_CORE_POINTS = 16
# Coverage repair: a body whose segment has more than (1 - COVER_QUANTILE) of its mesh vertices
# (the points coverage counts) in no body grows toward them by SHRINK_STEP per round, for at
# most this many rounds.
MAX_COVER_ROUNDS = 40
# Vertices used for fitting (with the surface samples); larger meshes are subsampled.
MAX_FIT_VERTICES = 20000
# Vertices whose coverage the separation step protects (larger meshes are subsampled).
MAX_COVER_POINTS = 6000
# Smallest body extent, relative to the model's size (degenerate segments).
MIN_SIZE_SHARE = 1e-3
# Mass: density when neither options.density nor options.total_mass is set (water, humans).
DEFAULT_DENSITY = 1000.0
# The mesh volume sets the default total mass only when it is at least this share of the
# bodies' union (an open surface can enclose next to nothing); else the union does.
MESH_VOLUME_SANE = 0.2
GRAVITY = 9.81
# Damping rates (1/s) are these gains over the body's time constant sqrt(L/g); the angular
# gain is twice the damping ratio of a body swinging about its joint.
LINEAR_DAMPING_GAIN = 0.02
ANGULAR_DAMPING_GAIN = 1.2
MAX_DAMPING = 0.999
# Joint friction torque: this share of the gravity torque of everything a joint carries.
JOINT_FRICTION_SHARE = 0.1
# Contact friction: Coulomb sliding coefficient; torsional and rolling friction are lengths
# (the lever arm of the contact patch), these shares of the model's height, or of the body's
# own radius where that is more (see contact_friction).
SLIDING_FRICTION = 0.9
TORSIONAL_FRICTION_SHARE = 0.02
ROLLING_FRICTION_SHARE = 0.01
ROUND_FRICTION_SHARE = 0.2
# Joint limits (radians).
SWING_MIN = math.radians(10.0)
SWING_MAX = math.radians(150.0)
TWIST_SPAN = math.radians(45.0)
# A parent seen within this share of its distance off the swing plane never blocks it.
SWING_PLANE_SHARE = 0.25
EPS = 1e-12

SHAPES = ("ellipsoid", "capsule", "box", "sphere")


@dataclass(slots=True)
class _Fit:
    """A body while it is being fitted and shrunk (mutable, private)."""

    shape: str
    axes: F64  # (3, 3) columns: local X, Y, Z in world
    centre: F64  # (3,) world
    size: F64  # shape parameters, see Body.size
    floor: F64  # smallest allowed size

    def copy(self) -> _Fit:
        return _Fit(self.shape, self.axes, self.centre.copy(), self.size.copy(), self.floor)


# ---------------------------------------------------------------- shape geometry


def level(shape: str, size: F64, q: F64) -> F64:
    """Scale s at which each local point q (n, 3) lies on the body's surface scaled by s.

    A point is inside the body when its level is <= 1 and inside the body grown by g when
    its level is <= 1 + g (uniform scaling about the centre).
    """
    q = np.asarray(q, np.float64)
    if shape in ("ellipsoid", "sphere"):
        radii = np.broadcast_to(size, (3,)) if shape == "ellipsoid" else np.full(3, size[0])
        return np.sqrt(((q / radii) ** 2).sum(axis=1))
    if shape == "box":
        return np.abs(q / size).max(axis=1)
    if shape == "capsule":
        return _capsule_level(float(size[0]), float(size[1]), q)
    raise ValueError(f"unknown body shape {shape!r}; choose one of {', '.join(SHAPES)}")


def _capsule_level(r: float, h: float, q: F64) -> F64:
    """Level of a capsule (radius r, half-height h along Y): solves dist(q, s*seg) = s*r."""
    rho = np.hypot(q[:, 0], q[:, 2])
    a = np.abs(q[:, 1])
    side = rho / r
    if h <= EPS:
        return np.sqrt(rho**2 + a**2) / r
    c = a**2 + rho**2
    b = 2.0 * a * h
    disc = np.maximum(b**2 + 4.0 * (r**2 - h**2) * c, 0.0)
    cap = 2.0 * c / np.maximum(b + np.sqrt(disc), EPS)
    return np.where(side * h >= a, side, cap)


def volume(shape: str, size: F64) -> float:
    """Volume of a body shape (m^3 for sizes in metres)."""
    if shape == "ellipsoid":
        return 4.0 / 3.0 * math.pi * float(np.prod(size))
    if shape == "box":
        return 8.0 * float(np.prod(size))
    if shape == "sphere":
        return 4.0 / 3.0 * math.pi * float(size[0]) ** 3
    r, h = float(size[0]), float(size[1])
    return math.pi * r * r * 2.0 * h + 4.0 / 3.0 * math.pi * r**3


def principal_inertia(shape: str, size: F64, mass: float) -> F64:
    """(3,) principal moments of a solid shape of the given mass about its centre, local axes."""
    if shape == "ellipsoid":
        a2 = np.asarray(size, np.float64) ** 2
        return mass / 5.0 * np.array([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])
    if shape == "box":
        a2 = np.asarray(size, np.float64) ** 2
        return mass / 3.0 * np.array([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])
    if shape == "sphere":
        return np.full(3, 0.4 * mass * float(size[0]) ** 2)
    r, h = float(size[0]), float(size[1])
    v_cyl, v_sph = 2.0 * math.pi * r * r * h, 4.0 / 3.0 * math.pi * r**3
    m_cyl = mass * v_cyl / (v_cyl + v_sph)
    m_sph = mass - m_cyl
    axial = 0.5 * m_cyl * r * r + 0.4 * m_sph * r * r
    across = m_cyl * (r * r / 4.0 + h * h / 3.0) + m_sph * (0.4 * r * r + h * h + 0.75 * h * r)
    return np.array([across, axial, across])


def support(shape: str, size: F64, axes: F64, u: F64) -> float:
    """Half-width of a body along world direction u (distance from centre to the tangent plane)."""
    d = axes.T @ (np.asarray(u, np.float64) / max(float(np.linalg.norm(u)), EPS))
    if shape == "ellipsoid":
        return float(np.sqrt(((d * size) ** 2).sum()))
    if shape == "box":
        return float((np.abs(d) * size).sum())
    if shape == "sphere":
        return float(size[0])
    return float(size[0] + size[1] * abs(d[1]))


def _unit_surface(n: int) -> F64:
    """(n, 3) deterministic, evenly spread unit-sphere directions (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    y = 1.0 - 2.0 * i / n
    t = math.pi * (1.0 + math.sqrt(5.0)) * i
    rr = np.sqrt(1.0 - y * y)
    return np.stack([rr * np.cos(t), y, rr * np.sin(t)], axis=1)


_SPHERE = _unit_surface(SURFACE_SAMPLES)
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)


def surface_points(shape: str, size: F64) -> F64:
    """(k, 3) points on a body's surface in its local frame."""
    s = _SPHERE
    if shape == "ellipsoid":
        return s * size
    if shape == "sphere":
        return s * size[0]
    if shape == "box":
        cube = s / np.abs(s).max(axis=1, keepdims=True)
        return np.vstack([cube, _CORNERS]) * size
    r, h = float(size[0]), float(size[1])
    caps = s * r + np.where(s[:, 1:2] >= 0, 1.0, -1.0) * np.array([0.0, h, 0.0])
    ring = s * np.array([r, 0.0, r]) / np.maximum(np.hypot(s[:, 0], s[:, 2]), EPS)[:, None]
    ring[:, 1] = s[:, 1] * h
    return np.vstack([caps, ring])


def sample_inside(shape: str, size: F64, n: int, rng: np.random.Generator) -> F64:
    """(n, 3) points uniformly distributed inside a body, local frame."""
    ball = rng.normal(size=(n, 3))
    ball *= (rng.random(n) ** (1.0 / 3.0) / np.linalg.norm(ball, axis=1))[:, None]
    if shape == "ellipsoid":
        return ball * size
    if shape == "sphere":
        return ball * size[0]
    if shape == "box":
        return (rng.random((n, 3)) * 2.0 - 1.0) * size
    r, h = float(size[0]), float(size[1])
    in_cyl = rng.random(n) < (2.0 * h) / (2.0 * h + 4.0 / 3.0 * r)
    cyl = ball[:, [0, 2]] / np.maximum(np.linalg.norm(ball[:, [0, 2]], axis=1), EPS)[:, None]
    cyl *= np.sqrt(rng.random(n))[:, None] * r
    pts = ball * r + np.where(ball[:, 1:2] >= 0, 1.0, -1.0) * np.array([0.0, h, 0.0])
    y = (rng.random(n) * 2.0 - 1.0) * h
    pts[in_cyl] = np.stack([cyl[:, 0], y, cyl[:, 1]], axis=1)[in_cyl]
    return pts


# ---------------------------------------------------------------- public helpers


def body_axes(body: Body) -> F64:
    """(3, 3) rotation matrix of a body (columns: local X, Y, Z in world)."""
    return np.asarray(Rotation.from_quat(body.rotation).as_matrix(), np.float64)


def body_level(body: Body, points: F64) -> F64:
    """Level (see :func:`level`) of world points (n, 3) with respect to a body."""
    local = (np.asarray(points, np.float64) - body.position) @ body_axes(body)
    return level(body.shape, body.size, local)


def overlap_ratio(a: Body, b: Body, *, samples: int, seed: int = 0) -> float:
    """Intersection volume of two bodies over the smaller one's volume (Monte Carlo)."""
    small, big = (a, b) if volume(a.shape, a.size) <= volume(b.shape, b.size) else (b, a)
    rng = np.random.default_rng(seed)
    local = sample_inside(small.shape, small.size, samples, rng)
    world = local @ body_axes(small).T + small.position
    return float(np.mean(body_level(big, world) <= 1.0))


def coverage(mesh: Mesh, skel: Skeleton, doll: Ragdoll, *, grow: float = COVERAGE_GROW) -> float:
    """Share of rigged vertices inside some body grown by ``grow`` (uniform scale about centre)."""
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    if len(verts) == 0:
        return 1.0
    inside = np.zeros(len(verts), bool)
    tree = cKDTree(verts)
    for body in doll.bodies:
        reach = (1.0 + grow) * support_radius(body)
        idx = np.asarray(tree.query_ball_point(body.position, reach), np.int64)
        if len(idx):
            inside[idx] |= body_level(body, verts[idx]) <= 1.0 + grow
    return float(inside.mean())


def support_radius(body: Body) -> float:
    """Radius of the smallest centred sphere holding the body."""
    s = np.asarray(body.size, np.float64)
    if body.shape == "box":
        return float(np.linalg.norm(s))
    if body.shape == "capsule":
        return float(s[0] + s[1])
    return float(s.max())


def adjacent_pairs(doll: Ragdoll) -> set[tuple[int, int]]:
    """Body index pairs (low, high) joined by a constraint or a loop's point constraint."""
    return ({(min(c.parent, c.child), max(c.parent, c.child)) for c in doll.constraints}
            | {(min(c.body1, c.body2), max(c.body1, c.body2)) for c in doll.loops})


def swing_axes(doll: Ragdoll, c: Constraint) -> tuple[F64, F64]:
    """World swing axes (swing_axis1, swing_axis2) of a constraint, both normal to its twist.

    swing_axis1 is the child body's local X made normal to the twist axis (its local Z when
    X is nearly parallel to the twist); swing_axis2 = twist_axis x swing_axis1.
    """
    return _swing_axes(body_axes(doll.bodies[c.child]), np.asarray(c.twist_axis, np.float64))


def _swing_axes(child_axes: F64, twist: F64) -> tuple[F64, F64]:
    for k in (0, 2, 1):
        v = child_axes[:, k] - (child_axes[:, k] @ twist) * twist
        n = float(np.linalg.norm(v))
        if n > 0.3:
            s1 = v / n
            return s1, np.cross(twist, s1)
    raise DegenerateSkeleton("no swing axis normal to a twist axis", stage="ragdoll")


def damping(length: float) -> tuple[float, float]:
    """(linear, angular) damping of a body of characteristic length L (m), Bullet-style.

    A body's own time constant is T = sqrt(L / g): small bodies swing fast (a pendulum of
    length L has angular frequency 1 / T). The damping rate is a gain over T (rate = k / T,
    1/s), so every body swings with the same damping ratio, about k / 2 (0.6 for the
    angular gain): small bodies settle as fast, relative to their own motion, as large ones
    instead of chattering. The result is the fraction of velocity removed per second,
    d = 1 - exp(-rate), clamped to [0, MAX_DAMPING] (Bullet's setDamping convention:
    v *= (1 - d) ** dt). The rate form, for engines that take one (PhysX, Jolt, Rapier,
    MuJoCo), is -ln(1 - d).
    """
    t = math.sqrt(max(length, EPS) / GRAVITY)
    lin = 1.0 - math.exp(-LINEAR_DAMPING_GAIN / t)
    ang = 1.0 - math.exp(-ANGULAR_DAMPING_GAIN / t)
    return min(lin, MAX_DAMPING), min(ang, MAX_DAMPING)


def joint_friction(doll: Ragdoll, c: Constraint) -> float:
    """Coulomb friction torque (N m) of a constraint, about each of its axes.

    JOINT_FRICTION_SHARE of the largest gravity torque its child side can exert about the
    pivot (g times the sum of mass times pivot distance over the child body and everything
    below it). Below 1 the limbs still swing freely under their own weight; a ragdoll that
    has landed is held in its pose instead of creeping, as dry friction in real joints does.
    """
    pivot = np.asarray(c.pivot, np.float64)
    below = {c.child}
    for k in doll.constraints:  # parents precede children
        if k.parent in below:
            below.add(k.child)
    moment = sum(doll.bodies[k].mass * float(np.linalg.norm(np.asarray(doll.bodies[k].position)
                                                              - pivot)) for k in below)
    return JOINT_FRICTION_SHARE * GRAVITY * moment


def vertical_span(doll: Ragdoll) -> tuple[float, float]:
    """Lowest and highest body point along up at bind pose."""
    up = np.asarray(doll.up, np.float64)
    lows, highs = [], []
    for b in doll.bodies:
        h = support(b.shape, np.asarray(b.size), body_axes(b), up)
        c = float(np.asarray(b.position) @ up)
        lows.append(c - h)
        highs.append(c + h)
    return min(lows), max(highs)


def contact_friction(doll: Ragdoll, body: Body) -> tuple[float, float, float]:
    """(sliding, torsional, rolling) friction of a body's contacts; the last two are lengths (m).

    Rolling and torsional friction are the lever arm at which the normal force resists
    rolling and spinning (MuJoCo's condim 6 coefficients, Bullet's rolling and spinning
    friction, PhysX/Jolt/Rapier lack them and damp instead). The arm is the larger of
    ROLLING_FRICTION_SHARE (TORSIONAL_FRICTION_SHARE) of the model's height and
    ROUND_FRICTION_SHARE of the body's radius (a box's or ellipsoid's smallest half size):
    the rigid shape stands in for soft flesh whose contact patch widens with its radius, so
    a big round trunk rocks to rest instead of rolling on. Engines that combine two bodies'
    coefficients take the larger (MuJoCo does).
    """
    low, high = vertical_span(doll)
    height = max(high - low, EPS)
    size = np.asarray(body.size, np.float64)
    radius = float(size[0]) if body.shape in ("capsule", "sphere") else float(size.min())
    own = ROUND_FRICTION_SHARE * radius
    return (SLIDING_FRICTION, max(TORSIONAL_FRICTION_SHARE * height, own),
            max(ROLLING_FRICTION_SHARE * height, own))


# ---------------------------------------------------------------- stage


def run(mesh: Mesh, skel: Skeleton, *, options: PipelineOptions) -> Ragdoll:
    """Fit bodies to the skeleton's segments, separate them, and joint them with cone twists.

    Mass: ``options.density`` times each body's own share of the bodies' union volume
    (space where adjacent bodies overlap is split between them); else ``options.total_mass``
    split by those shares; else the mesh's own volume at the density of water (about 70 kg
    for a human-sized model, scaling with volume), split the same way. Inertia is the
    shape's analytic principal inertia for that mass.
    """
    owner = np.where(np.asarray(mesh.rig_mask, bool), np.asarray(skel.vertex_joint, np.int64), -1)
    if not (owner >= 0).any():
        raise DegenerateSkeleton("no skeleton segment owns a rigged vertex", stage="ragdoll")
    unit = _UnitFrame.of(mesh)
    fits, joints, body_parent, edges, welds, rounds = _fit_and_separate(
        unit.mesh(mesh), unit.skeleton(skel), owner, options)
    fits = [unit.restore(f) for f in fits]
    welds = tuple(replace(c, pivot=frozen_array(unit.point(c.pivot))) for c in welds)
    loops = _loop_constraints(skel, joints, body_parent) + welds  # pivots from the real joints
    bodies = _make_bodies(fits, joints, skel, options, mesh_volume(mesh))
    constraints = tuple(
        _constraint(fits, int(p), i, skel, joints) for i, p in enumerate(body_parent) if p >= 0
    )
    disabled = tuple(sorted({(min(a, b), max(a, b)) for a, b in edges}))
    root = int(np.flatnonzero(body_parent < 0)[0])
    doll = Ragdoll(
        bodies=tuple(bodies), constraints=constraints, disabled_collisions=disabled, root=root,
        up=frozen_array(skel.up, np.float64), loops=loops,
    )
    return replace(doll, diagnostics=_diagnostics(mesh, skel, doll, rounds, options.seed))


@dataclass(frozen=True, slots=True)
class _UnitFrame:
    """Coordinates relative to the mesh's box, its longest side 1, rounded to UNIT_DIGITS:
    bodies are fitted and separated there, so that a mesh at another scale or place gets
    the same bodies, scaled and moved (its discrete choices see the same numbers)."""

    origin: F64
    size: float

    @staticmethod
    def of(mesh: Mesh) -> _UnitFrame:
        v = np.asarray(mesh.vertices, np.float64)
        return _UnitFrame(v.min(axis=0), max(float(np.ptp(v, axis=0).max()), EPS))

    def unit(self, xyz: F64) -> F64:
        return np.round((np.asarray(xyz, np.float64) - self.origin) / self.size, UNIT_DIGITS)

    def point(self, unit_xyz: F64) -> F64:
        return np.asarray(unit_xyz, np.float64) * self.size + self.origin

    def mesh(self, mesh: Mesh) -> Mesh:
        return replace(mesh, vertices=frozen_array(self.unit(mesh.vertices)))

    def skeleton(self, skel: Skeleton) -> Skeleton:
        return replace(skel, positions=frozen_array(self.unit(skel.positions)))

    def restore(self, f: _Fit) -> _Fit:
        return _Fit(f.shape, f.axes, self.point(f.centre), f.size * self.size, f.floor * self.size)


def _fit_and_separate(
    mesh: Mesh, skel: Skeleton, owner: I64, options: PipelineOptions
) -> tuple[list[_Fit], list[int], I64, set[tuple[int, int]], tuple[LoopConstraint, ...], int]:
    """Fitted, merged and separated bodies (in the unit frame), their joints, body tree,
    jointed pairs (tree, skeleton loops and welds), welds and the last shrink rounds."""
    rng = np.random.default_rng(options.seed)
    pts, label = _fit_points(mesh, skel, owner, rng)
    n_vert = min(int((owner >= 0).sum()), MAX_FIT_VERTICES)
    joints, groups = _segments(label)
    scale = float(np.ptp(pts, axis=0).max())
    for _ in range(MAX_MERGE_ROUNDS):
        body_parent = _body_tree(skel, joints)
        fits = [
            _fit_segment(pts[g], skel, j, options.shape, scale, whole=len(np.unique(label[g])) > 1)
            for j, g in zip(joints, groups, strict=True)
        ]
        _cover(fits, [_vertex_points(pts, g, n_vert) for g in groups])
        swallowed = _swallowed(fits, groups, body_parent, rng)
        if not swallowed:
            break
        joints, groups = _merge(joints, groups, body_parent, swallowed)
    edges = {(int(p), i) for i, p in enumerate(body_parent) if p >= 0}
    edges |= {(c.body1, c.body2) for c in _loop_constraints(skel, joints, body_parent)}
    cover = _cover_sample(mesh, rng)
    fits, rounds, welds = _separate_or_weld(fits, edges, cover, options.seed)
    return fits, joints, body_parent, edges, welds, rounds


def _holding_body(skel: Skeleton, body_of: dict[int, int], j: int) -> int:
    """The body of joint j or of its nearest ancestor owning one (a leaf owns none), else -1."""
    parents = np.asarray(skel.parents, np.int64)
    while j >= 0 and j not in body_of:
        j = int(parents[j])
    return body_of.get(j, -1)


def _loop_constraints(skel: Skeleton, joints: list[int],
                      body_parent: I64) -> tuple[LoopConstraint, ...]:
    """A point constraint for each skeleton loop, between the bodies holding its two ends,
    at their midpoint; none where those bodies are one or already joined."""
    body_of = {j: i for i, j in enumerate(joints)}
    tree = {(min(int(p), i), max(int(p), i)) for i, p in enumerate(body_parent) if p >= 0}
    out: list[LoopConstraint] = []
    seen: set[tuple[int, int]] = set()
    for ja, jb in skel.loops:
        a, b = _holding_body(skel, body_of, ja), _holding_body(skel, body_of, jb)
        pair = (min(a, b), max(a, b))
        if a < 0 or b < 0 or a == b or pair in tree or pair in seen:
            continue
        seen.add(pair)
        pivot = 0.5 * (np.asarray(skel.positions[ja], np.float64) + skel.positions[jb])
        out.append(LoopConstraint(body1=pair[0], body2=pair[1], pivot=frozen_array(pivot)))
    return tuple(out)


def _fit_points(mesh: Mesh, skel: Skeleton, owner: I64,
                rng: np.random.Generator) -> tuple[F64, I64]:
    """Rigged vertices plus area-uniform surface samples, each with its segment's joint.

    A sample takes, among its face's corner segments, the one whose bone is nearest.
    """
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    faces = faces[(owner[faces] >= 0).all(axis=1)]
    rigged = np.flatnonzero(owner >= 0)
    if len(rigged) > MAX_FIT_VERTICES:
        rigged = np.sort(rng.choice(rigged, size=MAX_FIT_VERTICES, replace=False))
    tri = verts[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if len(faces) == 0 or float(area.sum()) <= EPS:
        return verts[rigged], owner[rigged]
    face = rng.choice(len(faces), size=FIT_SURFACE_SAMPLES, p=area / area.sum())
    w = rng.random((FIT_SURFACE_SAMPLES, 2))
    flip = w.sum(axis=1) > 1.0
    w[flip] = 1.0 - w[flip]
    bary = np.column_stack([1.0 - w.sum(axis=1), w])
    samples = np.einsum("sk,skd->sd", bary, tri[face])
    cand = owner[faces[face]]
    dist = np.stack([_bone_distance(samples, cand[:, k], skel) for k in range(3)], axis=1)
    label = cand[np.arange(len(cand)), np.argmin(dist, axis=1)]
    return np.vstack([verts[rigged], samples]), np.concatenate([owner[rigged], label])


def _vertex_points(pts: F64, group: I64, n_vert: int) -> F64:
    """A segment's mesh vertices among its fit points (all its points when it has none)."""
    own = group[group < n_vert]
    return pts[own] if len(own) else pts[group]


def _bone_distance(points: F64, joint: I64, skel: Skeleton) -> F64:
    """Distance from each point to the nearest bone leaving its joint (joint -> a child)."""
    parents = np.asarray(skel.parents, np.int64)
    pos = np.asarray(skel.positions, np.float64)
    kids = [np.flatnonzero(parents == j) for j in range(len(parents))]
    width = max(1, max(len(k) for k in kids))
    ends = np.array([[pos[k[i % len(k)]] if len(k) else pos[j] for i in range(width)]
                     for j, k in enumerate(kids)])
    a = pos[joint][:, None, :]
    ab = ends[joint] - a
    t = np.clip(((points[:, None, :] - a) * ab).sum(2) / np.maximum((ab * ab).sum(2), EPS), 0, 1)
    d = np.linalg.norm(points[:, None, :] - (a + t[..., None] * ab), axis=2)
    return d.min(axis=1)


def _segments(owner: I64) -> tuple[list[int], list[I64]]:
    """Joints owning at least one vertex (ascending) and each one's vertex indices."""
    idx = np.flatnonzero(owner >= 0)
    if len(idx) == 0:
        return [], []
    order = idx[np.argsort(owner[idx], kind="stable")]
    keys, starts = np.unique(owner[order], return_index=True)
    groups = np.split(order, starts[1:])
    return [int(k) for k in keys], groups


def _body_tree(skel: Skeleton, joints: list[int]) -> I64:
    """Parent body of each body: the body of the nearest ancestor joint owning one.

    Bodies without any ancestor body hang from the first such body (the root body).
    """
    body_of = {j: i for i, j in enumerate(joints)}
    parents = np.asarray(skel.parents, np.int64)
    out = np.full(len(joints), -1, np.int64)
    for i, j in enumerate(joints):
        a = int(parents[j])
        while a >= 0 and a not in body_of:
            a = int(parents[a])
        out[i] = body_of[a] if a >= 0 else -1
    orphans = np.flatnonzero(out < 0)
    out[orphans[1:]] = orphans[0]
    return out


def _bone_direction(skel: Skeleton, j: int, centroid: F64) -> F64 | None:
    """Unit direction of joint j's bone: to its only child, else to its segment's centroid."""
    kids = np.flatnonzero(np.asarray(skel.parents) == j)
    target = skel.positions[kids[0]] if len(kids) == 1 else centroid
    d = np.asarray(target, np.float64) - skel.positions[j]
    n = float(np.linalg.norm(d))
    return d / n if n > EPS else None


def _frame(y: F64, pts: F64) -> F64:
    """Right-handed axes with local Y = y and local X = the widest spread normal to it."""
    flat = pts - pts.mean(axis=0)
    flat = flat - np.outer(flat @ y, y)
    _, vecs = np.linalg.eigh(flat.T @ flat)
    x = vecs[:, 2] - (vecs[:, 2] @ y) * y
    if np.linalg.norm(x) < 1e-6:
        x = np.eye(3)[int(np.argmin(np.abs(y)))]
        x = x - (x @ y) * y
    x /= np.linalg.norm(x)
    x = x if x[int(np.argmax(np.abs(x)))] > 0 else -x
    return np.stack([x, y, np.cross(x, y)], axis=1)


def _pca_y(pts: F64, toward: F64) -> F64:
    """First principal axis, pointing along ``toward`` (or its largest component positive)."""
    c = pts - pts.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    y = vecs[:, 2]
    s = y @ toward
    if abs(s) < 1e-9:
        s = y[int(np.argmax(np.abs(y)))]
    return y if s > 0 else -y


def _fit_segment(pts: F64, skel: Skeleton, j: int, shape: str, scale: float, *,
                 whole: bool = False) -> _Fit:
    """Fit a body to a segment's vertices, in the bone frame for limbs, else the PCA frame.

    ``whole`` bodies (several merged segments) are fitted in their PCA frame to all points.
    """
    kids = np.flatnonzero(np.asarray(skel.parents) == j)
    if whole:
        return _fit_in_frame(pts, _frame(_pca_y(pts, pts.mean(axis=0) - skel.positions[j]), pts),
                             shape, scale)
    if len(kids) == 1:
        pts = _limb_core(pts, skel.positions[j], skel.positions[kids[0]])
    centroid = pts.mean(axis=0)
    bone = _bone_direction(skel, j, centroid)
    toward = bone if bone is not None else centroid - skel.positions[j]
    pca = _fit_in_frame(pts, _frame(_pca_y(pts, toward), pts), shape, scale)
    if bone is None or len(pts) < 4:
        return pca
    limb = _fit_in_frame(pts, _frame(bone, pts), shape, scale)
    is_limb = int((np.asarray(skel.parents) == j).sum()) == 1
    slack = LIMB_FRAME_SLACK if is_limb else 1.0
    return limb if _fit_volume(limb) <= slack * _fit_volume(pca) else pca


def _limb_core(pts: F64, a: F64, b: F64) -> F64:
    """Points of a limb segment within CORE_RADIUS_FACTOR mid-bone radii of its bone a -> b.

    The radius is measured on the middle half of the bone, where no neighbouring segment's
    stray points reach; segments with too few points there are kept whole.
    """
    ab = np.asarray(b, np.float64) - a
    length2 = float(ab @ ab)
    if length2 <= EPS:
        return pts
    t = (pts - a) @ ab / length2
    rho = np.linalg.norm(pts - a - np.outer(t, ab), axis=1)
    mid = (t > 0.25) & (t < 0.75)
    if int(mid.sum()) < MIN_CORE_POINTS:
        return pts
    keep = rho <= CORE_RADIUS_FACTOR * float(np.quantile(rho[mid], FIT_QUANTILE))
    return pts[keep] if int(keep.sum()) >= MIN_CORE_POINTS else pts


def _fit_volume(f: _Fit) -> float:
    return volume(f.shape, f.size)


def _fit_in_frame(pts: F64, axes: F64, shape: str, scale: float) -> _Fit:
    """Robust extent in the given axes, scaled so FIT_QUANTILE of the points are inside."""
    q = pts @ axes
    lo = np.percentile(q, EXTENT_PERCENTILE, axis=0)
    hi = np.percentile(q, 100.0 - EXTENT_PERCENTILE, axis=0)
    tiny = MIN_SIZE_SHARE * scale
    half = np.maximum((hi - lo) / 2.0, tiny)
    centre_local = (hi + lo) / 2.0
    local = q - centre_local
    if shape == "capsule":
        r = max(float(np.quantile(np.hypot(local[:, 0], local[:, 2]), FIT_QUANTILE)), tiny)
        size = np.array([r, max(float(half[1]) - r, 0.0)])
    else:
        size = half.copy()
    size *= max(float(np.quantile(level(shape, size, local), FIT_QUANTILE)), EPS)
    size = np.maximum(size, np.array([tiny, 0.0]) if shape == "capsule" else tiny)
    return _Fit(shape, axes, axes @ centre_local, size, size * MIN_EXTENT_SHARE)


# ---------------------------------------------------------------- merging


def _swallowed(fits: list[_Fit], groups: list[I64], body_parent: I64,
               rng: np.random.Generator) -> set[int]:
    """Non-root bodies to merge into their parent's body (see MERGE_OVERLAP)."""
    out = {i for i, g in enumerate(groups) if len(g) < MIN_BODY_POINTS and body_parent[i] >= 0}
    adjacent = {(min(int(p), i), max(int(p), i)) for i, p in enumerate(body_parent) if p >= 0}
    for a, b in _near_pairs(fits):
        if a in out or b in out:
            continue
        share = _overlap_fit(fits[a], fits[b], rng)
        middle = _middle(body_parent, a, b)
        if middle >= 0 and body_parent[middle] >= 0 and share > BRIDGE_OVERLAP:
            out.add(middle)
            continue
        if share <= (ADJACENT_SWALLOW if (a, b) in adjacent else MERGE_OVERLAP):
            continue
        small, big = (a, b) if _fit_volume(fits[a]) <= _fit_volume(fits[b]) else (b, a)
        pick = small if body_parent[small] >= 0 else big
        if body_parent[pick] >= 0:
            out.add(pick)
    return out


def _middle(body_parent: I64, a: int, b: int) -> int:
    """The body between a grandparent and its grandchild (either order), else -1."""
    for x, y in ((a, b), (b, a)):
        m = int(body_parent[y])
        if m >= 0 and int(body_parent[m]) == x:
            return m
    return -1


def _merge(joints: list[int], groups: list[I64], body_parent: I64,
           gone: set[int]) -> tuple[list[int], list[I64]]:
    """Hand each removed body's points to its nearest kept ancestor body."""
    target = np.arange(len(joints))
    for i in range(len(joints)):
        k = i
        while k in gone:
            k = int(body_parent[k])
        target[i] = k
    keep = [i for i in range(len(joints)) if i not in gone]
    merged = [np.concatenate([groups[k] for k in np.flatnonzero(target == i)]) for i in keep]
    return [joints[i] for i in keep], merged


# ---------------------------------------------------------------- separation


def _separate_or_weld(fitted: list[_Fit], edges: set[tuple[int, int]], cover: F64,
                      seed: int) -> tuple[list[_Fit], int, tuple[LoopConstraint, ...]]:
    """Separate the fitted bodies (then regrow them), welding fused pairs instead.

    Two non-adjacent bodies that overlap as fitted, and whose separation leaves more than
    WELD_UNCOVERED_SHARE of the cover points uncovered between them, are one rigid piece
    the skeleton cannot see as a loop (a cup wall's front and back halves, split from one
    silhouette branch, meet at its sides): they get a fixed constraint, which makes them
    adjacent (``edges`` grows), and separation starts again. Returns the separated bodies,
    the shrink rounds of the last pass and the welds.
    """
    welds: list[LoopConstraint] = []
    while True:
        fits = [f.copy() for f in fitted]
        rounds = _separate(fits, edges, cover, seed)
        _regrow(fits, edges, cover, seed)
        weld = _fused_pair(fitted, fits, edges, cover) if len(welds) < MAX_WELDS else None
        if weld is None:
            return fits, rounds, tuple(welds)
        welds.append(weld)
        edges.add((weld.body1, weld.body2))


def _fused_pair(fitted: list[_Fit], fits: list[_Fit], edges: set[tuple[int, int]],
                cover: F64) -> LoopConstraint | None:
    """The weld of the non-adjacent pair, overlapping as ``fitted``, with most uncovered
    cover points between their separated ``fits`` (a point lies between the two bodies of
    least shape level); None when no pair has more than WELD_UNCOVERED_SHARE of them."""
    if len(fits) < 2:
        return None
    levels = np.array([_fit_level(f, cover) for f in fits])
    miss = np.flatnonzero((levels > 1.0 + COVERAGE_GROW).all(axis=0))
    if len(miss) <= WELD_UNCOVERED_SHARE * len(cover):
        return None
    two = np.sort(np.argsort(levels[:, miss], axis=0)[:2], axis=0)
    adjacent = {(min(a, b), max(a, b)) for a, b in edges}
    pairs, count = np.unique(two.T, axis=0, return_counts=True)
    for k in np.argsort(-count, kind="stable"):
        a, b = int(pairs[k, 0]), int(pairs[k, 1])
        if count[k] <= WELD_UNCOVERED_SHARE * len(cover):
            return None
        if (a, b) in adjacent or _apart(fitted[a], fitted[b]):
            continue
        between = cover[miss[(two[0] == a) & (two[1] == b)]]
        return LoopConstraint(body1=a, body2=b, pivot=frozen_array(between.mean(axis=0)),
                              kind="fixed")
    return None


def _separate(fits: list[_Fit], edges: set[tuple[int, int]], cover: F64, seed: int) -> int:
    """Shrink bodies until non-adjacent ones are apart and adjacent ones overlap little.

    Of each offending pair, the body whose cut uncovers fewer of the ``cover`` points (those
    no other body holds) is cut; the smaller one on a tie.
    """
    adjacent = {(min(a, b), max(a, b)) for a, b in edges}
    rng = np.random.default_rng(seed)
    held = np.array([_fit_level(f, cover) <= 1.0 + COVERAGE_GROW for f in fits])
    for rounds in range(MAX_SHRINK_ROUNDS):
        offenders = [
            (a, b) for a, b in _near_pairs(fits)
            if (_overlap_fit(fits[a], fits[b], rng) > ADJACENT_OVERLAP_LIMIT
                if (a, b) in adjacent else not _apart(fits[a], fits[b]))
        ]
        if not offenders:
            return rounds
        moved = False
        for a, b in offenders:
            moved |= _shrink_pair(fits, a, b, cover, held)
        if not moved:
            return rounds
    return MAX_SHRINK_ROUNDS


def _regrow(fits: list[_Fit], edges: set[tuple[int, int]], cover: F64, seed: int) -> None:
    """Grow bodies toward the cover points none holds, wherever they stay separated.

    Separation cuts bodies back and can leave mesh between them uncovered; a neighbour may
    then take it instead. Each uncovered point goes to the body it lies nearest to (least
    shape level); a growth step is kept only if that body stays apart from non-adjacent
    bodies and within the adjacent overlap limit.
    """
    adjacent = {(min(a, b), max(a, b)) for a, b in edges}
    rng = np.random.default_rng(seed)
    for _ in range(MAX_COVER_ROUNDS):
        levels = np.array([_fit_level(f, cover) for f in fits])
        miss = (levels > 1.0 + COVERAGE_GROW).all(axis=0)
        if not miss.any():
            return
        nearest = np.argmin(levels[:, miss], axis=0)
        grew = False
        for i in (int(k) for k in np.unique(nearest)):
            trial = fits[i].copy()
            _grow(trial, cover[miss][nearest == i])
            if _keeps_apart(trial, i, fits, adjacent, rng):
                fits[i] = trial
                grew = True
        if not grew:
            return


def _keeps_apart(trial: _Fit, i: int, fits: list[_Fit], adjacent: set[tuple[int, int]],
                 rng: np.random.Generator) -> bool:
    """True when ``trial`` in place of body i keeps every separation rule."""
    gap = 1.0 + SEPARATION_GAP
    for j, g in enumerate(fits):
        if j == i or np.linalg.norm(g.centre - trial.centre) > (_fit_radius(trial) + _fit_radius(g)) * gap:
            continue
        if (min(i, j), max(i, j)) in adjacent:
            if _overlap_fit(trial, g, rng) > ADJACENT_OVERLAP_LIMIT:
                return False
        elif not _apart(trial, g):
            return False
    return True


def _cover_sample(mesh: Mesh, rng: np.random.Generator) -> F64:
    """At most MAX_COVER_POINTS rigged vertices, the points whose coverage separation keeps."""
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    if len(verts) > MAX_COVER_POINTS:
        verts = verts[np.sort(rng.choice(len(verts), size=MAX_COVER_POINTS, replace=False))]
    return verts


def _fit_radius(f: _Fit) -> float:
    return float(f.size[0] + f.size[1]) if f.shape == "capsule" else float(np.linalg.norm(f.size))


def _near_pairs(fits: list[_Fit]) -> list[tuple[int, int]]:
    """Pairs (a < b) whose bounding spheres meet."""
    centres = np.array([f.centre for f in fits])
    radii = np.array([_fit_radius(f) for f in fits]) * (1.0 + SEPARATION_GAP)
    if len(fits) < 2:
        return []
    tree = cKDTree(centres)
    pairs = tree.query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    if len(pairs) == 0:
        return []
    d = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
    keep = pairs[d <= radii[pairs[:, 0]] + radii[pairs[:, 1]]]
    return sorted((int(min(a, b)), int(max(a, b))) for a, b in keep)


def _fit_level(f: _Fit, world: F64) -> F64:
    return level(f.shape, f.size, (world - f.centre) @ f.axes)


def _fit_surface(f: _Fit) -> F64:
    return surface_points(f.shape, f.size) @ f.axes.T + f.centre


def _apart(a: _Fit, b: _Fit) -> bool:
    """True when each body's surface samples lie outside the other grown by SEPARATION_GAP."""
    lim = 1.0 + SEPARATION_GAP
    return bool(_fit_level(b, _fit_surface(a)).min() > lim and _fit_level(a, _fit_surface(b)).min() > lim)


def _overlap_fit(a: _Fit, b: _Fit, rng: np.random.Generator) -> float:
    small, big = (a, b) if _fit_volume(a) <= _fit_volume(b) else (b, a)
    pts = sample_inside(small.shape, small.size, OVERLAP_SAMPLES // 4, rng) @ small.axes.T + small.centre
    return float(np.mean(_fit_level(big, pts) <= 1.0))


def _shrink_pair(fits: list[_Fit], a: int, b: int, cover: F64, held: NDArray[np.bool_]) -> bool:
    """Make the one cut (of either body, any CUT_MODES) that uncovers fewest points.

    Cuts face the other body. ``held`` (bodies, points) says which body holds which cover
    point; it is kept current. Returns False when neither body can shrink any more.
    """
    options = []
    for i, j in ((a, b), (b, a)):
        others = held.sum(axis=0) - held[i]
        for mode in CUT_MODES:
            trial = fits[i].copy()
            if not _cut(trial, fits[j].centre - fits[i].centre, mode):
                continue
            now = _fit_level(trial, cover) <= 1.0 + COVERAGE_GROW
            lost = int(np.count_nonzero(held[i] & ~now & (others == 0)))
            options.append((lost, _fit_volume(fits[i]), i, trial, now))
    if not options:
        return False
    _, _, i, trial, now = min(options, key=lambda o: (o[0], o[1]))
    fits[i] = trial
    held[i] = now
    return True


def _cut(f: _Fit, toward: F64, mode: str = "mixed") -> bool:
    """Shrink a body's extent facing world direction ``toward``, keeping the far side fixed.

    ``mixed`` cuts every local axis by how much it faces ``toward``; ``axial`` only the
    axis facing it most (a capsule's length), ``radial`` only the others (its radius).
    """
    n = float(np.linalg.norm(toward))
    d = f.axes.T @ (toward / n) if n > EPS else np.array([0.0, 1.0, 0.0])
    w = d * d
    if mode != "mixed":
        major = np.zeros(3)
        major[1 if f.shape == "capsule" else int(np.argmax(w))] = 1.0
        w = w * major if mode == "axial" else w * (1.0 - major)
        w = w / max(float(w.sum()), EPS)
    old = f.size.copy()
    shift = np.zeros(3)
    if f.shape == "capsule":
        r, h = float(f.size[0]), float(f.size[1])
        dy = SHRINK_STEP * (h + r) * w[1] / 2.0
        dh = min(dy, h - float(f.floor[1]))
        dr = SHRINK_STEP * r * (w[0] + w[2]) / 2.0 + (dy - dh)
        dr = min(dr, r - float(f.floor[0]))
        f.size = np.array([r - dr, h - dh])
        radial = np.array([d[0], 0.0, d[2]])
        radial = radial / max(float(np.linalg.norm(radial)), EPS)
        shift = -np.sign(d[1]) * dh * np.array([0.0, 1.0, 0.0]) - dr * radial
    else:
        delta = np.minimum(SHRINK_STEP * f.size * w, 2.0 * (f.size - f.floor)) / 2.0
        f.size = f.size - delta
        shift = -np.sign(d) * delta
    f.centre = f.centre + f.axes @ shift
    return bool(np.any(f.size < old - EPS))


def _cover(fits: list[_Fit], segments: list[F64]) -> None:
    """Grow bodies toward their segment's points that no body contains."""
    allpts = np.vstack(segments)
    tree = cKDTree(allpts)
    start = np.cumsum([0] + [len(p) for p in segments])
    held = [_held(f, allpts, tree) for f in fits]
    for _ in range(MAX_COVER_ROUNDS):
        inside = np.zeros(len(allpts), bool)
        inside[np.concatenate(held)] = True
        grew = False
        for i, f in enumerate(fits):
            miss = segments[i][~inside[start[i]:start[i + 1]]]
            if len(miss) > (1.0 - COVER_QUANTILE) * len(segments[i]):
                _grow(f, miss)
                held[i] = _held(f, allpts, tree)
                grew = True
        if not grew:
            return


def _held(f: _Fit, pts: F64, tree: cKDTree) -> I64:
    """Indices of the points (indexed by ``tree``) inside a body."""
    idx = np.asarray(tree.query_ball_point(f.centre, _fit_radius(f) * (1.0 + EPS)), np.int64)
    return idx[_fit_level(f, pts[idx]) <= 1.0] if len(idx) else idx


def _grow(f: _Fit, miss: F64) -> None:
    """Extend a body toward world points (k, 3) outside it, per local axis by their reach."""
    q = (miss - f.centre) @ f.axes
    if f.shape == "capsule":
        r, h = float(f.size[0]), float(f.size[1])
        extent = np.array([r, h + r, r])
    else:
        extent = np.asarray(f.size, np.float64)
    reach = ((q / extent) ** 2).mean(axis=0)
    delta = SHRINK_STEP * extent * reach / max(float(reach.max()), EPS)
    side = np.sign(q).mean(axis=0)
    if f.shape == "capsule":
        dr = max(float(delta[0]), float(delta[2]))
        f.size = np.array([r + dr, h + max(float(delta[1]) - dr, 0.0)])
    else:
        f.size = f.size + delta
    f.centre = f.centre + f.axes @ (side * delta)


# ---------------------------------------------------------------- bodies and joints


def _own_volumes(fits: list[_Fit], seed: int) -> F64:
    """Each body's volume with space shared by k bodies counted 1/k to each (Monte Carlo).

    Their sum is the volume of the bodies' union, so overlaps near joints add no mass.
    """
    rng = np.random.default_rng(seed)
    out = np.zeros(len(fits))
    for i, f in enumerate(fits):
        pts = sample_inside(f.shape, f.size, OVERLAP_SAMPLES, rng) @ f.axes.T + f.centre
        k = np.ones(len(pts))
        for j, g in enumerate(fits):
            if j != i:
                k += _fit_level(g, pts) <= 1.0
        out[i] = _fit_volume(f) * float(np.mean(1.0 / k))
    return out


def _density(own: F64, options: PipelineOptions, mesh_vol: float) -> float:
    """kg/m^3 of the bodies: options.density; else options.total_mass over the bodies' union
    volume; else a total of DEFAULT_DENSITY x the mesh volume (the bodies' union is larger
    than the mesh, 1.5-2x, so water density on the bodies would overweigh the model)."""
    union = max(float(own.sum()), EPS)
    if options.density is not None:
        return float(options.density)
    if options.total_mass is not None:
        return float(options.total_mass) / union
    volume = mesh_vol if MESH_VOLUME_SANE * union <= mesh_vol <= union else union
    return DEFAULT_DENSITY * volume / union


def mesh_volume(mesh: Mesh) -> float:
    """Enclosed volume of the rigged surface (signed tetrahedra, exact when closed; a
    near-closed surface with small holes gives a close value)."""
    faces = mesh.faces[np.asarray(mesh.rig_mask, bool)[mesh.faces].all(axis=1)]
    tri = np.asarray(mesh.vertices, np.float64)[faces]
    tri = tri - tri.reshape(-1, 3).mean(axis=0)
    return abs(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)


def _quat(axes: F64) -> F64:
    """[x, y, z, w] of a rotation matrix, normalized, w >= 0 (first nonzero positive if w = 0)."""
    q = np.asarray(Rotation.from_matrix(axes).as_quat(), np.float64)
    q /= np.linalg.norm(q)
    lead = q[3] if abs(q[3]) > 1e-12 else q[np.flatnonzero(np.abs(q) > 1e-12)[0]]
    return q if lead > 0 else -q


def _finish_shape(f: _Fit) -> tuple[str, F64]:
    """A capsule with no cylinder left is a sphere."""
    if f.shape == "capsule" and f.size[1] <= MIN_SIZE_SHARE * f.size[0]:
        return "sphere", f.size[:1].copy()
    return f.shape, f.size.copy()


def _make_bodies(fits: list[_Fit], joints: list[int], skel: Skeleton,
                 options: PipelineOptions, body_volume_hint: float) -> list[Body]:
    own = _own_volumes(fits, options.seed)
    rho = _density(own, options, body_volume_hint)
    bodies = []
    for f, j, v in zip(fits, joints, own, strict=True):
        shape, size = _finish_shape(f)
        mass = rho * float(v)
        length = 2.0 * (float(size.max()) + (float(size[0]) if shape == "capsule" else 0.0))
        lin, ang = damping(length)
        bodies.append(Body(
            name=skel.names[j], joint=j, shape=shape, size=frozen_array(size),
            position=frozen_array(f.centre), rotation=frozen_array(_quat(f.axes)), mass=mass,
            inertia=frozen_array(principal_inertia(shape, size, mass)),
            linear_damping=lin, angular_damping=ang,
        ))
    return bodies


def _constraint(fits: list[_Fit], p: int, c: int, skel: Skeleton, joints: list[int]) -> Constraint:
    """Cone twist at the child's joint, twisting along the child's bone."""
    j = joints[c]
    pivot = np.asarray(skel.positions[j], np.float64)
    child = fits[c]
    twist = _bone_direction(skel, j, child.centre)
    if twist is None:
        twist = child.axes[:, 1]
    s1, s2 = _swing_axes(child.axes, twist)
    span1 = _swing_span(fits[p], child, pivot, twist, s2)
    span2 = _swing_span(fits[p], child, pivot, twist, s1)
    return Constraint(
        parent=p, child=c, pivot=frozen_array(pivot), twist_axis=frozen_array(twist),
        swing_span1=span1, swing_span2=span2, twist_span=TWIST_SPAN,
    )


def _swing_span(parent: _Fit, child: _Fit, pivot: F64, twist: F64, motion: F64) -> float:
    """Largest swing (radians) moving the twist axis along ``motion`` before the child meets
    the parent: the angle from the twist axis to the parent's centre in the swing plane, less
    the parent's and the child's angular half-widths seen from the pivot; [10, 150] degrees.
    """
    back = parent.centre - pivot
    dist = float(np.linalg.norm(back))
    along, across = float(back @ twist), float(abs(back @ motion))
    if dist <= EPS or math.hypot(along, across) < SWING_PLANE_SHARE * dist:
        return SWING_MAX
    theta = math.atan2(across, along)
    beta = math.atan2(support(parent.shape, parent.size, parent.axes, motion), dist)
    reach = max(float(np.linalg.norm(child.centre - pivot)), EPS)
    gamma = math.atan2(support(child.shape, child.size, child.axes, motion), reach)
    return float(np.clip(theta - beta - gamma, SWING_MIN, SWING_MAX))


def _diagnostics(mesh: Mesh, skel: Skeleton, doll: Ragdoll, rounds: int, seed: int) -> dict[str, float]:
    """Body count, total mass, worst overlaps and vertex coverage."""
    adjacent = adjacent_pairs(doll)
    worst_far, worst_adj = 0.0, 0.0
    for a, b in _near_pairs([_as_fit(x) for x in doll.bodies]):
        r = overlap_ratio(doll.bodies[a], doll.bodies[b], samples=OVERLAP_SAMPLES, seed=seed)
        if (a, b) in adjacent:
            worst_adj = max(worst_adj, r)
        else:
            worst_far = max(worst_far, r)
    return {
        "bodies": len(doll.bodies),
        "total_mass": float(sum(b.mass for b in doll.bodies)),
        "max_overlap_nonadjacent": worst_far,
        "max_overlap_adjacent": worst_adj,
        "coverage": coverage(mesh, skel, doll),
        "shrink_rounds": rounds,
        "welds": sum(c.kind == "fixed" for c in doll.loops),
    }


def _as_fit(b: Body) -> _Fit:
    size = np.asarray(b.size, np.float64)
    return _Fit(b.shape, body_axes(b), np.asarray(b.position, np.float64), size, size)
