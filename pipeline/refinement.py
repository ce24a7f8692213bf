"""Lifting and refinement: give every chordal-axis point a depth inside the body.

Two methods, both returning a :class:`CurveSkeleton` in the mesh's world frame:

* ``raycast`` (default): cast a ray along the view direction through each axis point and
  take the middle of the first entry/exit interval. A leaf branch whose points mostly see
  two separate intervals covers two overlapping limbs (a quadruped's near and far legs)
  and is split into two branches.
* ``second_projection``: the 2014 report's section 2.1.3. A rough lift (median depth of
  the vertices under each point) feeds the decomposition; each branch's vertices are then
  projected onto the plane holding the view direction and the branch, and every axis
  point takes the mean depth of its four nearest second-silhouette vertices.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.spatial import cKDTree

from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.geometry import RigSurface, inside_spans
from autoragdoll.pipeline.results import (
    F64,
    I64,
    BoolA,
    ChordalAxis,
    CurveSkeleton,
    Decomposition,
    Mesh,
    Projection,
    frozen_array,
)

STAGE = "refinement"
SPLIT_SHARE = 0.3  # share of a leaf branch's points seeing two intervals to split it
GAP_SHARE = 0.15  # a gap must exceed this share of the first interval to count
THIN_SPAN = 0.25  # spans inside the body shallower than this share of a ray's deepest are skipped
# Depth continuity along a branch (see _track), in units of the branch's median radius: a
# span that is not a point's own choice costs OFF_TRACK, a thin one THIN_COST more.
OFF_TRACK = 0.5
THIN_COST = 0.5
SECOND_NEIGHBOURS = 4  # the report's four nearest neighbours
# Concave hull of a branch's second projection: shapely's ratio, the longest hull edge kept as a
# share of the range between the shortest and longest edge of the points' triangulation
# (0 most concave, 1 the convex hull).
SECOND_HULL_RATIO = 0.3


def raycast(mesh: Mesh, proj: Projection, axis: ChordalAxis,
            surface: RigSurface | None = None) -> CurveSkeleton:
    """Lift the axis by ray casting along the view direction (first hit interval).

    ``surface`` is the run's shared ray index over the rigged faces (built when absent).
    """
    rig = surface if surface is not None else RigSurface.build(mesh)
    if rig.empty:
        raise DegenerateSkeleton("no rigged faces to cast rays against", stage=STAGE)
    branches3: list[F64] = []
    radii: list[F64] = []
    ends: list[tuple[int, int]] = []
    split = 0
    copies: list[tuple[int, int]] = []
    for b, (pts2, (first, second, two)) in enumerate(
            zip(axis.branches, _intervals(rig, proj, list(axis.branches),
                                               list(axis.branch_radius)), strict=True)):
        depth = _fill_missing(first)
        p3 = _to_world(proj, pts2, depth)
        a, z = (int(x) for x in axis.branch_nodes[b])
        is_leaf = axis.node_degree[z] == 1 or axis.node_degree[a] == 1
        branches3.append(p3)
        radii.append(np.asarray(axis.branch_radius[b], np.float64))
        ends.append((a, z))
        if is_leaf and two.mean() >= SPLIT_SHARE:
            far = _to_world(proj, pts2, _fill_missing(np.where(np.isnan(second), first, second)))
            leaf_end = z if axis.node_degree[z] == 1 else a
            new_node = len(axis.nodes) + split
            branches3.append(far)
            radii.append(np.asarray(axis.branch_radius[b], np.float64))
            ends.append((a, new_node) if leaf_end == z else (new_node, z))
            copies.append((new_node, leaf_end))
            split += 1
    nodes = _node_positions(len(axis.nodes) + split, branches3, ends)
    return _curve(nodes, branches3, ends, radii, "raycast", {"split_branches": split},
                  tuple(copies))


def slab_lift(mesh: Mesh, proj: Projection, axis: ChordalAxis) -> CurveSkeleton:
    """Rough lift: each point takes the median depth of the vertices projected near it."""
    rigged = np.flatnonzero(mesh.rig_mask)
    tree = cKDTree(proj.points[rigged])
    depth_all = proj.depth[rigged]
    branches3, radii, ends = [], [], []
    for b, pts2 in enumerate(axis.branches):
        r = np.maximum(np.asarray(axis.branch_radius[b]), 1e-9)
        near = tree.query_ball_point(pts2, r=r)
        d = np.array([np.median(depth_all[i]) if len(i) else np.nan for i in near])
        if np.all(np.isnan(d)):
            _, i = tree.query(pts2)
            d = depth_all[i]
        branches3.append(_to_world(proj, pts2, _fill_missing(d)))
        radii.append(np.asarray(axis.branch_radius[b], np.float64))
        ends.append((int(axis.branch_nodes[b, 0]), int(axis.branch_nodes[b, 1])))
    nodes = _node_positions(len(axis.nodes), branches3, ends)
    return _curve(nodes, branches3, ends, radii, "slab", {})


def second_projection(mesh: Mesh, proj: Projection, rough: CurveSkeleton,
                      decomposition: Decomposition) -> CurveSkeleton:
    """The report's per-branch second projection with four nearest neighbours."""
    d = proj.basis[2]
    v = mesh.vertices
    branches3 = []
    for k, pts in enumerate(rough.branches):
        own = v[decomposition.vertex_branch == k]
        if len(own) < 4:
            branches3.append(pts)
            continue
        e = pts[-1] - pts[0]
        e = e - (e @ d) * d
        e = e / max(float(np.linalg.norm(e)), 1e-12)
        outline = _second_outline(np.stack([own @ e, own @ d], axis=1))
        _, idx = cKDTree(outline[:, :1]).query((pts @ e)[:, None], k=min(SECOND_NEIGHBOURS,
                                                                          len(outline)))
        depth = outline[np.atleast_2d(idx.T).T, 1].reshape(len(pts), -1).mean(axis=1)
        branches3.append(pts + (depth - pts @ d)[:, None] * d[None])
    ends = [(int(a), int(z)) for a, z in rough.branch_nodes]
    nodes = _node_positions(len(rough.nodes), branches3, ends)
    return _curve(nodes, branches3, ends, list(rough.branch_radius), "second_projection", {},
                  rough.node_copies)


# ----------------------------------------------------------------------------- helpers


def _intervals(rig: RigSurface, proj: Projection, branches: list[F64],
               radii: list[F64] | None = None) -> list[tuple[F64, F64, F64]]:
    """Per point of each branch: middle depth of its near and of its far interval, and
    whether two exist.

    Returns (first (k,), second (k,), two (k,) bool) per branch: NaN where a ray misses
    (``second`` where it finds under two spans); ``two`` where two thick spans lie apart.
    One ray per point, cast along the view direction from in front of the whole mesh; all
    branches' rays go in one query (each ray's hits do not depend on the others). Each
    point's near interval is the first thick one (see THIN_SPAN) and its far one the last,
    unless another keeps the branch's depth continuous (:func:`_track`, with ``radii`` the
    branches' (k,) radii): one leg seen behind another, thinner in places, is followed
    along its length rather than swapped for the other leg where it narrows.
    """
    u, v, d = proj.basis
    lo = float(proj.depth.min()) - 1.0 - float(np.ptp(proj.depth))
    pts2 = np.concatenate(branches) if branches else np.zeros((0, 2))
    origins = pts2[:, :1] * u + pts2[:, 1:2] * v + lo * d
    dirs = np.broadcast_to(d, origins.shape)
    ray, loc, entering = rig.all_crossings(origins, np.ascontiguousarray(dirs))
    k = len(pts2)
    spans: list[F64] = [np.zeros((0, 2))] * k
    two = np.zeros(k, bool)
    if len(ray):
        t = loc @ d
        order = np.lexsort((t, ray))
        ray, t, entering = ray[order], t[order], entering[order]
        starts = np.flatnonzero(np.concatenate([[True], ray[1:] != ray[:-1]]))
        stops = np.append(starts[1:], len(ray))
        for i, a, z in zip(ray[starts].tolist(), starts.tolist(), stops.tolist(), strict=True):
            hits = inside_spans(*_dedupe(t[a:z], entering[a:z]))
            if len(hits) < 2:
                continue
            spans[i] = hits[: len(hits) // 2 * 2].reshape(-1, 2)  # unnested odd: pairs in order
            thick = _thick_spans(hits)
            two[i] = len(thick) >= 4 and thick[2] - thick[1] > GAP_SHARE * (thick[1] - thick[0])
    out = []
    lo_i = 0
    for b, pts in enumerate(branches):
        own = spans[lo_i:lo_i + len(pts)]
        scale = _track_scale(pts, None if radii is None else radii[b])
        first = _track(own, scale, far=False)
        second = np.where([len(x) >= 2 for x in own], _track(own, scale, far=True), np.nan)
        out.append((first, second, two[lo_i:lo_i + len(pts)]))
        lo_i += len(pts)
    return out


def _track_scale(pts: F64, radius: F64 | None) -> float:
    """Depth change that costs one unit along a branch: its median radius (else its mean
    point spacing)."""
    if radius is not None and len(radius) and float(np.median(radius)) > 0.0:
        return float(np.median(radius))
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1) if len(pts) > 1 else np.ones(1)
    return max(float(step.mean()), 1e-12)


def _track(spans: list[F64], scale: float, *, far: bool) -> F64:
    """(k,) middle depth of one span per point, NaN where a ray found none: the path through
    the points' spans that costs least, a depth jump costing its size over ``scale`` and a
    span costing OFF_TRACK where it is not the point's own choice (the first thick span, or
    the last with ``far``) and THIN_COST more where it is thin (Viterbi)."""
    k = len(spans)
    out = np.full(k, np.nan)
    mids, unary = [], []
    for sp in spans:
        if len(sp) == 0:
            mids.append(np.zeros(0))
            unary.append(np.zeros(0))
            continue
        depth = sp[:, 1] - sp[:, 0]
        thick = depth >= THIN_SPAN * depth.max()
        own = int(np.flatnonzero(thick)[-1 if far else 0])
        cost = np.where(np.arange(len(sp)) == own, 0.0, OFF_TRACK) + np.where(thick, 0.0, THIN_COST)
        mids.append(sp.mean(axis=1))
        unary.append(cost)
    seen = [i for i in range(k) if len(mids[i])]
    if not seen:
        return out
    total = unary[seen[0]].copy()
    back: list[I64] = []
    for prev, cur in zip(seen[:-1], seen[1:], strict=True):
        jump = np.abs(mids[cur][:, None] - mids[prev][None, :]) / scale + total[None, :]
        back.append(np.argmin(jump, axis=1))
        total = jump.min(axis=1) + unary[cur]
    pick = int(np.argmin(total))
    for step in range(len(seen) - 1, -1, -1):
        out[seen[step]] = mids[seen[step]][pick]
        if step:
            pick = int(back[step - 1][pick])
    return out


def _thick_spans(hits: F64) -> F64:
    """The spans (start, end pairs) at least THIN_SPAN as deep as the deepest: a coat's wall
    or a limb grazed at its edge in front of the body is no body to lift a point into."""
    if len(hits) < 4 or len(hits) % 2:
        return hits
    spans = hits.reshape(-1, 2)
    depth = spans[:, 1] - spans[:, 0]
    return np.asarray(spans[depth >= THIN_SPAN * depth.max()].reshape(-1), np.float64)


def _dedupe(t: F64, entering: BoolA, eps: float = 1e-9) -> tuple[F64, BoolA]:
    """Drop repeated hits (a ray through a shared edge hits both faces)."""
    if len(t) < 2:
        return t, entering
    scale = max(float(abs(t).max()), 1.0)
    keep = np.concatenate([[True], np.diff(t) > eps * scale])
    return np.asarray(t[keep], np.float64), entering[keep]


def _fill_missing(depth: F64) -> F64:
    """Interpolate NaN depths along the branch from their neighbours."""
    d = np.asarray(depth, np.float64).copy()
    ok = ~np.isnan(d)
    if ok.all():
        return d
    if not ok.any():
        return np.zeros_like(d)
    idx = np.arange(len(d))
    d[~ok] = np.interp(idx[~ok], idx[ok], d[ok])
    return d


def _to_world(proj: Projection, pts2: F64, depth: F64) -> F64:
    """Image points with depths back into world coordinates."""
    u, v, d = proj.basis
    return np.asarray(pts2[:, :1] * u + pts2[:, 1:2] * v + depth[:, None] * d, np.float64)


def _node_positions(count: int, branches: list[F64], ends: list[tuple[int, int]]) -> F64:
    """Each node at the mean of its incident branch end points; branch ends snapped to it."""
    acc = np.zeros((count, 3))
    n = np.zeros(count)
    for p, (a, z) in zip(branches, ends, strict=True):
        acc[a] += p[0]
        acc[z] += p[-1]
        n[a] += 1
        n[z] += 1
    nodes = acc / np.maximum(n, 1)[:, None]
    for p, (a, z) in zip(branches, ends, strict=True):
        p[0], p[-1] = nodes[a], nodes[z]
    return nodes


def _second_outline(pts: F64) -> F64:
    """Outline vertices of the branch's second projection (a concave hull)."""
    hull = shapely.concave_hull(shapely.multipoints(pts), ratio=SECOND_HULL_RATIO)
    coords = shapely.get_coordinates(hull)
    return np.asarray(coords if len(coords) >= 3 else pts, np.float64)


def _curve(nodes: F64, branches: list[F64], ends: list[tuple[int, int]], radii: list[F64],
           method: str, diag: dict[str, int],
           copies: tuple[tuple[int, int], ...] = ()) -> CurveSkeleton:
    """Package a CurveSkeleton with frozen arrays."""
    return CurveSkeleton(
        nodes=frozen_array(nodes, np.float64),
        branches=tuple(frozen_array(b, np.float64) for b in branches),
        branch_nodes=frozen_array(np.array(ends, np.int64).reshape(-1, 2), np.int64),
        branch_radius=tuple(frozen_array(r, np.float64) for r in radii),
        method=method,
        diagnostics=diag,
        node_copies=copies,
    )

