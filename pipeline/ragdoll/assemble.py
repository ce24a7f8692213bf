"""Assemble: the stage itself. Fit, merge and separate the bodies in a unit frame, then make
the :class:`Ragdoll` result: bodies with mass, inertia, damping and friction, cone-twist
joints with limits and friction, loop constraints and welds, and the world's gravity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import geometry
from autoragdoll.pipeline.biped_template import FINGER_BONES
from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.ragdoll import fit as fitting
from autoragdoll.pipeline.ragdoll import merge, physics, separate
from autoragdoll.pipeline.ragdoll.fit import OVERLAP_SAMPLES, Fit
from autoragdoll.pipeline.ragdoll.measure import (
    adjacent_pairs,
    coverage,
    overlap_ratios,
    swing_axes,
)
from autoragdoll.pipeline.ragdoll.shapes import EPS, shape_of, vector_norm
from autoragdoll.pipeline.results import (
    F64,
    I64,
    Body,
    Constraint,
    ContactFriction,
    LoopConstraint,
    Mesh,
    Ragdoll,
    Skeleton,
    frozen_array,
)

# Digits kept of unit-frame coordinates (see _UnitFrame).
UNIT_DIGITS = 12
# Mass: density when neither options.density nor options.total_mass is set (water, humans).
DEFAULT_DENSITY = 1000.0
# The mesh volume sets the default total mass only when it is at least this share of the
# bodies' union (an open surface can enclose next to nothing); else the union does.
MESH_VOLUME_SANE = 0.2
# Joint limits (radians).
SWING_MIN = math.radians(10.0)
SWING_MAX = math.radians(150.0)
TWIST_SPAN = math.radians(45.0)
# A parent seen within this share of its distance off the swing plane never blocks it.
SWING_PLANE_SHARE = 0.25


def run(mesh: Mesh, skel: Skeleton, *, options: PipelineOptions) -> Ragdoll:
    """Fit bodies to the skeleton's segments, separate them, and joint them with cone twists.

    Mass: ``options.density`` times each body's own share of the bodies' union volume
    (space where adjacent bodies overlap is split between them); else ``options.total_mass``
    split by those shares; else the mesh's own volume at the density of water (about 70 kg
    for a human-sized model, scaling with volume), split the same way. Inertia is the
    shape's analytic principal inertia for that mass; damping, friction and gravity are
    in :mod:`autoragdoll.pipeline.ragdoll.physics`.
    """
    owner = np.where(np.asarray(mesh.rig_mask, bool), np.asarray(skel.vertex_joint, np.int64), -1)
    owner = _without_fingers(owner, skel)
    if not (owner >= 0).any():
        raise DegenerateSkeleton("no skeleton segment owns a rigged vertex", stage="ragdoll")
    unit = _UnitFrame.of(mesh)
    fits, joints, body_parent, edges, welds, rounds = _fit_and_separate(
        unit.mesh(mesh), unit.skeleton(skel), owner, options)
    fits = [unit.restore(f) for f in fits]
    welds = tuple(replace(c, pivot=frozen_array(unit.point(c.pivot))) for c in welds)
    loops = _loop_constraints(skel, joints, body_parent) + welds  # pivots from the real joints
    up = frozen_array(skel.up, np.float64)
    bodies, axes, span, friction = _make_bodies(fits, joints, skel, options, mesh_volume(mesh),
                                                bool(mesh.watertight), up)
    tree = [(int(p), i) for i, p in enumerate(body_parent) if p >= 0]
    constraints = tuple(_constraint(fits, bodies, axes, tree, p, i, skel, joints)
                        for p, i in tree)
    disabled = tuple(sorted({(min(a, b), max(a, b)) for a, b in edges}))
    root = int(np.flatnonzero(body_parent < 0)[0])
    doll = Ragdoll(
        bodies=tuple(bodies), constraints=constraints, disabled_collisions=disabled, root=root,
        up=up, gravity=physics.GRAVITY, vertical_span=span, friction=friction, loops=loops,
    )
    return replace(doll, diagnostics=_diagnostics(mesh, doll, axes, rounds))


def _without_fingers(owner: I64, skel: Skeleton) -> I64:
    """Vertex owners with each finger joint's vertices given to the hand it grows from:
    fingers get no bodies (as in game ragdolls; bodies that small destabilise the contacts),
    and their mass moves with the hand."""
    finger = {skel.names.index(name) for role, name in skel.humanoid.items()
              if role.removeprefix("left").removeprefix("right") in FINGER_BONES}
    if not finger:
        return owner
    to = np.arange(len(skel.names))
    parents = np.asarray(skel.parents, np.int64)
    for j in sorted(finger):
        k = j
        while k in finger and parents[k] >= 0:
            k = int(parents[k])
        to[j] = k
    return np.where(owner >= 0, to[np.maximum(owner, 0)], owner)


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
        lo, hi = geometry.bounds(v)
        return _UnitFrame(lo, max(float((hi - lo).max()), EPS))

    def unit(self, xyz: F64) -> F64:
        return np.round((np.asarray(xyz, np.float64) - self.origin) / self.size, UNIT_DIGITS)

    def point(self, unit_xyz: F64) -> F64:
        return np.asarray(unit_xyz, np.float64) * self.size + self.origin

    def mesh(self, mesh: Mesh) -> Mesh:
        return replace(mesh, vertices=frozen_array(self.unit(mesh.vertices)))

    def skeleton(self, skel: Skeleton) -> Skeleton:
        return replace(skel, positions=frozen_array(self.unit(skel.positions)))

    def restore(self, f: Fit) -> Fit:
        return Fit(f.shape, f.axes, self.point(f.centre), f.size * self.size, f.floor * self.size)


def _fit_and_separate(
    mesh: Mesh, skel: Skeleton, owner: I64, options: PipelineOptions
) -> tuple[list[Fit], list[int], I64, set[tuple[int, int]], tuple[LoopConstraint, ...], int]:
    """Fitted, merged and separated bodies (in the unit frame), their joints, body tree,
    jointed pairs (tree, skeleton loops and welds), welds and the last shrink rounds."""
    rng = np.random.default_rng(options.seed)
    pts, label = fitting.fit_points(mesh, skel, owner, rng)
    n_vert = min(int((owner >= 0).sum()), fitting.MAX_FIT_VERTICES)
    joints, groups = fitting.segments(label)
    scale = float(geometry.extent(pts).max())
    shape = shape_of(options.shape)
    fitted: dict[tuple[int, bytes], Fit] = {}  # a segment a merge left alone fits the same

    def fit(j: int, g: I64) -> Fit:
        key = (j, g.tobytes())
        if key not in fitted:
            fitted[key] = fitting.fit_segment(pts[g], skel, j, shape, scale,
                                              whole=len(np.unique(label[g])) > 1)
        return fitted[key].copy()

    for _ in range(merge.MAX_MERGE_ROUNDS):
        body_parent = fitting.body_tree(skel, joints)
        fits = [fit(j, g) for j, g in zip(joints, groups, strict=True)]
        fitting.cover(fits, [fitting.vertex_points(pts, g, n_vert) for g in groups])
        gone = merge.swallowed(fits, groups, body_parent)
        if not gone:
            break
        joints, groups = merge.merge(joints, groups, body_parent, gone)
    edges = {(int(p), i) for i, p in enumerate(body_parent) if p >= 0}
    edges |= {(c.body1, c.body2) for c in _loop_constraints(skel, joints, body_parent)}
    cover = separate.cover_sample(mesh, rng)
    fits, rounds, welds = separate.separate_or_weld(fits, edges, cover)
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


def _own_volumes(fits: list[Fit]) -> F64:
    """Each body's volume with space shared by k bodies counted 1/k to each (quasi-Monte
    Carlo: the fixed volume samples of :meth:`Shape.lattice_draws`).

    Their sum is the volume of the bodies' union, so overlaps near joints add no mass.
    """
    out = np.zeros(len(fits))
    near: list[list[int]] = [[] for _ in fits]  # bodies whose bounding spheres meet
    for a, b in fitting.near_pairs(fits):
        near[a].append(b)
        near[b].append(a)
    samples = fitting.samples_inside(fits, OVERLAP_SAMPLES)
    tests = [(i, j) for i in range(len(fits)) for j in sorted(near[i])]
    held = fitting.inside_many([(fits[j], samples[i]) for i, j in tests])
    k = [np.ones(len(pts)) for pts in samples]
    for (i, _), h in zip(tests, held, strict=True):
        k[i] += h
    for i, f in enumerate(fits):
        out[i] = f.volume() * float(np.mean(1.0 / k[i]))
    return out


def _density(own: F64, options: PipelineOptions, mesh_vol: float, closed: bool) -> float:
    """kg/m^3 of the bodies: options.density; else options.total_mass over the bodies' union
    volume; else a total of DEFAULT_DENSITY x the mesh volume (the bodies' union is larger
    than the mesh, 1.5-2x, so water density on the bodies would overweigh the model). A
    closed mesh's volume is exact and always used; an open one's only when plausible."""
    union = max(float(own.sum()), EPS)
    if options.density is not None:
        return float(options.density)
    if options.total_mass is not None:
        return float(options.total_mass) / union
    plausible = MESH_VOLUME_SANE * union <= mesh_vol <= union
    volume = mesh_vol if (closed and mesh_vol > EPS) or plausible else union
    return DEFAULT_DENSITY * volume / union


def mesh_volume(mesh: Mesh) -> float:
    """Enclosed volume of the rigged surface (signed tetrahedra, exact when closed; a
    near-closed surface with small holes gives a close value)."""
    faces = geometry.rigged_faces(mesh)
    if len(faces) == 0:
        return 0.0
    vt = np.asarray(mesh.vertices, np.float64).T.copy()
    # one (m, 3) corner table per coordinate, centred on the mean corner (each coordinate's
    # corners summed in order, face after face, as numpy sums the (3m, 3) corner rows), then
    # stored corner by corner, (3, m)
    x, y, z = ((xk - np.cumsum(xk.ravel())[-1] / xk.size).T.copy()
               for xk in (vt[k][faces] for k in range(3)))
    cx = y[1] * z[2] - z[1] * y[2]  # b x c, b and c the 2nd and 3rd corners:
    cy = z[1] * x[2] - x[1] * z[2]  # np.cross's own sums
    cz = x[1] * y[2] - y[1] * x[2]
    # a . (b x c) with einsum's order of the three products (first and last, then middle)
    dots = (x[0] * cx + z[0] * cz) + y[0] * cy
    return abs(float(dots.sum()) / 6.0)


def _quats(axes: list[F64]) -> list[F64]:
    """[x, y, z, w] of each rotation matrix, normalized, w >= 0 (first nonzero positive if
    w = 0): one scipy call, each row normalised as np.linalg.norm does."""
    out = []
    for q in np.asarray(Rotation.from_matrix(np.array(axes).reshape(-1, 3, 3)).as_quat(),
                        np.float64):
        q = q / math.sqrt(float(q.dot(q)))
        lead = q[3] if abs(q[3]) > EPS else q[np.flatnonzero(np.abs(q) > EPS)[0]]
        out.append(q if lead > 0 else -q)
    return out


def _make_bodies(fits: list[Fit], joints: list[int], skel: Skeleton, options: PipelineOptions,
                 body_volume_hint: float, closed: bool, up: F64
                 ) -> tuple[list[Body], list[F64], tuple[float, float], ContactFriction]:
    """The bodies, their axes (each Body.axes), the model's span along up and its
    model-wide contact friction."""
    own = _own_volumes(fits)
    rho = _density(own, options, body_volume_hint, closed)
    finished = [f.shape.finish(f.size) for f in fits]
    quats = _quats([f.axes for f in fits])
    axes = list(np.asarray(Rotation.from_quat(np.array(quats).reshape(-1, 4)).as_matrix(),
                           np.float64))
    span = physics.vertical_span(up, [s.kind for s, _ in finished], [z for _, z in finished],
                                 axes, [f.centre for f in fits])
    model = physics.model_friction(span)
    bodies = []
    for f, j, v, (shape, size), q in zip(fits, joints, own, finished, quats, strict=True):
        mass = rho * float(v)
        lin, ang = physics.damping(shape.length(size))
        bodies.append(Body(
            name=skel.names[j], joint=j, shape=shape.kind, size=frozen_array(size),
            position=frozen_array(f.centre), rotation=frozen_array(q), mass=mass,
            inertia=frozen_array(shape.principal_inertia(size, mass)),
            linear_damping=lin, angular_damping=ang,
            friction=physics.contact_friction(model, shape.kind, size),
        ))
    return bodies, axes, span, model


def _constraint(fits: list[Fit], bodies: list[Body], axes: list[F64], tree: list[tuple[int, int]],
                p: int, c: int, skel: Skeleton, joints: list[int]) -> Constraint:
    """Cone twist at the child's joint, twisting along the child's bone."""
    j = joints[c]
    pivot = np.asarray(skel.positions[j], np.float64)
    child = fits[c]
    twist = fitting.bone_direction(skel, j, child.centre)
    if twist is None:
        twist = child.axes[:, 1]
    s1, s2 = swing_axes(child.axes, twist)
    span1 = _swing_span(fits[p], child, pivot, twist, s2)
    span2 = _swing_span(fits[p], child, pivot, twist, s1)
    unit_twist = twist / vector_norm(twist)
    axis1, axis2 = swing_axes(axes[c], unit_twist)
    friction = physics.joint_friction(tree, c, pivot, [b.mass for b in bodies],
                                      [b.position for b in bodies])
    return Constraint(
        parent=p, child=c, pivot=frozen_array(pivot), twist_axis=frozen_array(unit_twist),
        swing_axis1=frozen_array(axis1), swing_axis2=frozen_array(axis2),
        swing_span1=span1, swing_span2=span2, twist_span=TWIST_SPAN, friction_torque=friction,
    )


def _swing_span(parent: Fit, child: Fit, pivot: F64, twist: F64, motion: F64) -> float:
    """Largest swing (radians) moving the twist axis along ``motion`` before the child meets
    the parent: the angle from the twist axis to the parent's centre in the swing plane, less
    the parent's and the child's angular half-widths seen from the pivot; [10, 150] degrees.
    """
    back = parent.centre - pivot
    dist = vector_norm(back)
    along, across = float(back @ twist), float(abs(back @ motion))
    if dist <= EPS or math.hypot(along, across) < SWING_PLANE_SHARE * dist:
        return SWING_MAX
    theta = math.atan2(across, along)
    beta = math.atan2(parent.support(motion), dist)
    reach = max(vector_norm(child.centre - pivot), EPS)
    gamma = math.atan2(child.support(motion), reach)
    return float(np.clip(theta - beta - gamma, SWING_MIN, SWING_MAX))


def _diagnostics(mesh: Mesh, doll: Ragdoll, axes: list[F64], rounds: int) -> dict[str, float]:
    """Body count, total mass, worst overlaps and vertex coverage (``axes``: each Body.axes)."""
    adjacent = adjacent_pairs(doll)
    worst_far, worst_adj = 0.0, 0.0
    pairs = fitting.near_pairs([_as_fit(x, a) for x, a in zip(doll.bodies, axes, strict=True)])
    ratios = overlap_ratios(doll.bodies, pairs, samples=OVERLAP_SAMPLES, axes=axes)
    for (a, b), r in zip(pairs, ratios, strict=True):
        if (a, b) in adjacent:
            worst_adj = max(worst_adj, r)
        else:
            worst_far = max(worst_far, r)
    return {
        "bodies": len(doll.bodies),
        "total_mass": float(sum(b.mass for b in doll.bodies)),
        "max_overlap_nonadjacent": worst_far,
        "max_overlap_adjacent": worst_adj,
        "coverage": coverage(mesh, doll, axes=axes),
        "shrink_rounds": rounds,
        "welds": sum(c.kind == "fixed" for c in doll.loops),
    }


def _as_fit(b: Body, axes: F64) -> Fit:
    size = np.asarray(b.size, np.float64)
    return Fit(shape_of(b.shape), axes, np.asarray(b.position, np.float64), size, size)
