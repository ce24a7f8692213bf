"""Measurements of a finished ragdoll: levels, overlaps, coverage, joint pairs, swing axes."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.ragdoll.shapes import cross3, inside, shape_of, vector_norm
from autoragdoll.pipeline.results import F64, Body, Mesh, Ragdoll

# Coverage counts a vertex inside a body grown (scaled about its centre) by this share.
COVERAGE_GROW = 0.05
# A child axis is usable as a swing axis when its part normal to the twist is this long.
MIN_SWING_NORM = 0.3


def body_level(body: Body, points: F64) -> F64:
    """Shape level (see :meth:`Shape.level`) of world points (n, 3) with respect to a body."""
    local = (np.asarray(points, np.float64) - body.position) @ body.axes
    return shape_of(body.shape).level(body.size, local)


def body_volume(body: Body) -> float:
    """Volume of a body's shape (m^3)."""
    return shape_of(body.shape).volume(body.size)


def overlap_ratio(a: Body, b: Body, *, samples: int, seed: int = 0) -> float:
    """Intersection volume of two bodies over the smaller one's volume (Monte Carlo)."""
    small, big = (a, b) if body_volume(a) <= body_volume(b) else (b, a)
    rng = np.random.default_rng(seed)
    local = shape_of(small.shape).sample_inside(small.size, samples, rng)
    world = local @ small.axes.T + small.position
    return float(np.mean(body_level(big, world) <= 1.0))


def overlap_ratios(bodies: Sequence[Body], pairs: Sequence[tuple[int, int]], *, samples: int,
                   axes: Sequence[F64] | None = None) -> list[float]:
    """Intersection volume of each pair of bodies (indices) over the smaller one's volume:
    the share of its ``samples`` low-discrepancy volume samples (:meth:`Shape.lattice_draws`)
    inside the other, each body's placed (and its frame made, unless ``axes`` gives them)
    once."""
    frame = {i: bodies[i].axes if axes is None else axes[i] for pair in pairs for i in pair}
    volume = {i: body_volume(bodies[i]) for i in frame}
    world: dict[int, F64] = {}
    out = []
    for a, b in pairs:
        small, big = (a, b) if volume[a] <= volume[b] else (b, a)
        if small not in world:
            body = bodies[small]
            shape = shape_of(body.shape)
            local = shape.place(body.size, shape.lattice_draws(samples))
            world[small] = local @ frame[small].T + body.position
        held = inside(shape_of(bodies[big].shape), bodies[big].size, bodies[big].position,
                      frame[big], world[small])
        out.append(int(np.count_nonzero(held)) / len(held))  # np.mean's number
    return out


def coverage(mesh: Mesh, doll: Ragdoll, *, grow: float = COVERAGE_GROW,
             axes: Sequence[F64] | None = None) -> float:
    """Share of rigged vertices inside some body grown by ``grow`` (uniform scale about
    centre); ``axes`` are the bodies' frames when already made."""
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    if len(verts) == 0:
        return 1.0
    inside = np.zeros(len(verts), bool)
    tree = cKDTree(verts, balanced_tree=False, compact_nodes=False)  # faster to build; same balls
    for i, body in enumerate(doll.bodies):
        reach = (1.0 + grow) * support_radius(body)
        idx = np.asarray(tree.query_ball_point(body.position, reach), np.int64)
        if len(idx):
            frame = body.axes if axes is None else axes[i]
            local = (verts[idx] - body.position) @ frame
            inside[idx] |= shape_of(body.shape).level(body.size, local) <= 1.0 + grow
    return float(inside.mean())


def support_radius(body: Body) -> float:
    """Radius of the smallest centred sphere holding the body."""
    return shape_of(body.shape).radius(np.asarray(body.size, np.float64))


def adjacent_pairs(doll: Ragdoll) -> set[tuple[int, int]]:
    """Body index pairs (low, high) joined by a constraint or a loop's point constraint."""
    return ({(min(c.parent, c.child), max(c.parent, c.child)) for c in doll.constraints}
            | {(min(c.body1, c.body2), max(c.body1, c.body2)) for c in doll.loops})


def swing_axes(child_axes: F64, twist: F64) -> tuple[F64, F64]:
    """World swing axes (swing_axis1, swing_axis2) of a joint, both normal to its twist.

    swing_axis1 is the child body's local X made normal to the twist axis (its local Z, then
    Y, when X is nearly parallel to the twist); swing_axis2 = twist_axis x swing_axis1.
    """
    for k in (0, 2, 1):
        v = child_axes[:, k] - (child_axes[:, k] @ twist) * twist
        n = vector_norm(v)
        if n > MIN_SWING_NORM:
            s1 = v / n
            return s1, cross3(twist, s1)
    raise DegenerateSkeleton("no swing axis normal to a twist axis", stage="ragdoll")
