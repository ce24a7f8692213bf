"""Fit: one body per skeleton segment, fitted to its points in a bone-aligned or PCA frame.

A body being fitted is a mutable :class:`Fit`; the segments' points are the rigged
vertices plus area-uniform surface samples (long triangles of coarse meshes have no
vertices along their length). Also here: the geometry of fits that merging and separation
share (bounding-sphere pairs, separation test, Monte Carlo overlap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from autoragdoll.pipeline import geometry
from autoragdoll.pipeline.ragdoll.shapes import (
    EPS,
    Shape,
    clear_of,
    cross3,
    inside,
    quantile,
    quantiles,
    row_norms,
    vector_norm,
    within_ball,
)
from autoragdoll.pipeline.results import F64, I64, Mesh, Skeleton

# Fitting: share of a segment's vertices the fitted body contains; percentile of the extent.
FIT_QUANTILE = 0.9
# Coverage repair target: share of a segment's vertices that must lie in some body.
COVER_QUANTILE = 0.95
EXTENT_PERCENTILE = 1.0
# A limb keeps its bone-aligned frame unless the PCA frame is this much smaller in volume.
LIMB_FRAME_SLACK = 1.15
# Non-adjacent bodies end separated: each one's surface lies outside the other grown by this.
SEPARATION_GAP = 0.03
# Each shrink (and growth) step changes this share of a body's extent.
SHRINK_STEP = 0.05
# A body never shrinks below this share of its fitted extent along any axis.
MIN_EXTENT_SHARE = 0.2
# Area-uniform samples of the rigged surface that bodies are fitted to with the vertices.
FIT_SURFACE_SAMPLES = 20000
# Low-discrepancy volume samples (see shapes.lattice_draws) of a body for its own volume
# (the space it shares counted in part) and for the diagnostics' overlap ratios, and of the
# smaller body of a pair for the overlap share that merging and separation test. On the
# final bodies of the 23 dev models these estimate as closely as 4x as many random samples
# did (own-volume shares: median error 0.84% either way against 2^17 random samples; pair
# overlap shares: rms error 1.09% at 256 against 1.18% for 1024 random).
OVERLAP_SAMPLES = 1024
PAIR_SAMPLES = 256
# A limb's core: points within this many mid-bone radii of its bone (drops stray labels).
CORE_RADIUS_FACTOR = 1.15
MIN_CORE_POINTS = 16
# The middle of a bone, as fractions of its length, where a limb's radius is measured.
CORE_SPAN = (0.25, 0.75)
# Coverage repair: a body whose segment has more than (1 - COVER_QUANTILE) of its mesh vertices
# (the points coverage counts) in no body grows toward them by SHRINK_STEP per round, for at
# most this many rounds.
MAX_COVER_ROUNDS = 40
# Vertices used for fitting (with the surface samples); larger meshes are subsampled.
MAX_FIT_VERTICES = 20000
# Smallest body extent, relative to the model's size (degenerate segments).
MIN_SIZE_SHARE = 1e-3
# Frames: a cross axis shorter than this is degenerate; an axis whose dot product with the
# direction it should point along is below this counts as normal to it.
MIN_AXIS_NORM = 1e-6
MIN_ALIGNMENT = 1e-9


@dataclass(slots=True)
class Fit:
    """A body while it is being fitted and shrunk (mutable)."""

    shape: Shape
    axes: F64  # (3, 3) columns: local X, Y, Z in world
    centre: F64  # (3,) world
    size: F64  # shape parameters, see Body.size
    floor: F64  # smallest allowed size

    def copy(self) -> Fit:
        return Fit(self.shape, self.axes, self.centre.copy(), self.size.copy(), self.floor)

    def level(self, world: F64) -> F64:
        """Shape level of world points (n, 3)."""
        return self.shape.level(self.size, (world - self.centre) @ self.axes)

    def inside(self, world: F64) -> NDArray[np.bool_]:
        """Whether each world point (n, 3) is inside (see :func:`shapes.inside`)."""
        return inside(self.shape, self.size, self.centre, self.axes, world)

    def surface(self) -> F64:
        """(k, 3) world points on the surface."""
        return self.shape.surface_points(self.size) @ self.axes.T + self.centre

    def volume(self) -> float:
        return self.shape.volume(self.size)

    def reach(self) -> float:
        """Bounding radius about the centre (see :meth:`Shape.reach`)."""
        return self.shape.reach(self.size)

    def support(self, u: F64) -> float:
        """Half-width along world direction u (centre to the tangent plane)."""
        d = self.axes.T @ (np.asarray(u, np.float64) / max(vector_norm(u), EPS))
        return self.shape.support(self.size, d)

    def volume_points(self, n: int) -> F64:
        """(n, 3) world points spread evenly inside (see :meth:`Shape.lattice_draws`)."""
        local = self.shape.place(self.size, self.shape.lattice_draws(n))
        return local @ self.axes.T + self.centre


def fit_points(mesh: Mesh, skel: Skeleton, owner: I64,
                rng: np.random.Generator) -> tuple[F64, I64]:
    """Rigged vertices plus area-uniform surface samples, each with its segment's joint.

    A sample takes, among its face's corner segments, the one whose bone is nearest.
    """
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    owned = owner >= 0
    faces = faces if owned.all() else faces[geometry.all_marked(owned, faces)]
    rigged = np.flatnonzero(owner >= 0)
    if len(rigged) > MAX_FIT_VERTICES:
        rigged = np.sort(rng.choice(rigged, size=MAX_FIT_VERTICES, replace=False))
    area = _cross_lengths(verts, faces)
    if len(faces) == 0 or float(area.sum()) <= EPS:
        return verts[rigged], owner[rigged]
    # Its own draw order (faces by rng.choice, then barycentrics): the fitted bodies, and the
    # physics checks tuned on them, depend on this stream.
    face = rng.choice(len(faces), size=FIT_SURFACE_SAMPLES, p=area / area.sum())
    w = rng.random((FIT_SURFACE_SAMPLES, 2))
    flip = w.sum(axis=1) > 1.0
    w[flip] = 1.0 - w[flip]
    bary = np.column_stack([1.0 - w.sum(axis=1), w])
    samples = np.einsum("sk,skd->sd", bary, verts[faces[face]])
    cand = owner[faces[face]]
    label = cand[:, 0].copy()
    mixed = np.flatnonzero((cand[:, 1] != cand[:, 0]) | (cand[:, 2] != cand[:, 0]))
    if len(mixed):  # a face within one segment needs no distances
        label[mixed] = _nearest_candidate(samples[mixed], cand[mixed], skel)
    return np.vstack([verts[rigged], samples]), np.concatenate([owner[rigged], label])


def _cross_lengths(verts: F64, faces: I64) -> F64:
    """Twice each face's area: row_norms(cross_rows(v1 - v0, v2 - v0)), the same products and
    sums, on one contiguous array per coordinate and corner (faster than the rows' columns)."""
    vx, vy, vz = verts.T.copy()
    out = np.empty(len(faces))
    for lo in range(0, len(faces), geometry.FACE_CHUNK):  # blocks of faces: the same numbers
        f0, f1, f2 = faces[lo:lo + geometry.FACE_CHUNK].T.copy()
        x0, y0, z0 = vx[f0], vy[f0], vz[f0]
        ax, ay, az = vx[f1] - x0, vy[f1] - y0, vz[f1] - z0
        bx, by, bz = vx[f2] - x0, vy[f2] - y0, vz[f2] - z0
        cx = ay * bz - az * by
        cy = az * bx - ax * bz
        cz = ax * by - ay * bx
        out[lo:lo + geometry.FACE_CHUNK] = np.sqrt(cx * cx + cy * cy + cz * cz)
    return out


def vertex_points(pts: F64, group: I64, n_vert: int) -> F64:
    """A segment's mesh vertices among its fit points (all its points when it has none)."""
    own = group[group < n_vert]
    return pts[own] if len(own) else pts[group]


def bone_ends(skel: Skeleton) -> F64:
    """(joints, w, 3) far ends of the bones leaving each joint (its children, repeated to
    the largest child count w; the joint itself when it has none)."""
    parents = np.asarray(skel.parents, np.int64)
    pos = np.asarray(skel.positions, np.float64)
    kids = [np.flatnonzero(parents == j) for j in range(len(parents))]
    width = max(1, max(len(k) for k in kids))
    return np.array([[pos[k[i % len(k)]] if len(k) else pos[j] for i in range(width)]
                     for j, k in enumerate(kids)])


def bone_distance(points: F64, joint: I64, skel: Skeleton, ends: F64 | None = None) -> F64:
    """Distance from each point to the nearest bone leaving its joint (joint -> a child);
    ``ends`` is :func:`bone_ends` of the skeleton when already made.

    Each point is measured against its own joint's bones only (``ends`` repeats them up to
    the widest joint's count, and a repeat changes no minimum): the same distances."""
    ends = bone_ends(skel) if ends is None else ends
    pos = np.asarray(skel.positions, np.float64)
    parents = np.asarray(skel.parents, np.int64)
    width = np.maximum(np.bincount(parents[parents >= 0], minlength=len(parents)), 1)[joint]
    out = np.empty(len(joint), np.float64)
    for w in (int(v) for v in np.unique(width)):
        at = np.flatnonzero(width == w)
        j = joint[at]
        a = np.broadcast_to(pos[j][:, None, :], (len(at), w, 3))
        out[at] = geometry.paired_segment_distance(points[at], a, ends[j, :w]).min(axis=1)
    return out


def _nearest_candidate(points: F64, cand: I64, skel: Skeleton) -> I64:
    """Of each point's three candidate joints (rows of ``cand``), the one whose bone is
    nearest, the first on a tie; a candidate equal to an earlier one takes its distance."""
    ends = bone_ends(skel)
    dist = np.empty(cand.shape, np.float64)
    dist[:, 0] = bone_distance(points, cand[:, 0], skel, ends)
    for k in (1, 2):
        dist[:, k] = dist[:, 0]
        for e in range(1, k):
            same = cand[:, k] == cand[:, e]
            dist[same, k] = dist[same, e]
        new = np.flatnonzero((cand[:, k:k + 1] != cand[:, :k]).all(axis=1))
        dist[new, k] = bone_distance(points[new], cand[new, k], skel, ends)
    return np.asarray(cand[np.arange(len(cand)), np.argmin(dist, axis=1)], np.int64)


def segments(owner: I64) -> tuple[list[int], list[I64]]:
    """Joints owning at least one vertex (ascending) and each one's vertex indices."""
    idx = np.flatnonzero(owner >= 0)
    if len(idx) == 0:
        return [], []
    order = idx[np.argsort(owner[idx], kind="stable")]
    keys, starts = np.unique(owner[order], return_index=True)
    groups = np.split(order, starts[1:])
    return [int(k) for k in keys], groups


def body_tree(skel: Skeleton, joints: list[int]) -> I64:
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


def bone_direction(skel: Skeleton, j: int, centroid: F64) -> F64 | None:
    """Unit direction of joint j's bone: to its only child, else to its segment's centroid."""
    kids = np.flatnonzero(np.asarray(skel.parents) == j)
    target = skel.positions[kids[0]] if len(kids) == 1 else centroid
    d = np.asarray(target, np.float64) - skel.positions[j]
    n = vector_norm(d)
    return d / n if n > EPS else None


def _frame(y: F64, centred: F64) -> F64:
    """Right-handed axes with local Y = y and local X = the widest spread normal to it, of
    points less their mean."""
    flat = centred - np.outer(centred @ y, y)
    _, vecs = np.linalg.eigh(flat.T @ flat)
    x = vecs[:, 2] - (vecs[:, 2] @ y) * y
    if vector_norm(x) < MIN_AXIS_NORM:
        x = np.eye(3)[int(np.argmin(np.abs(y)))]
        x = x - (x @ y) * y
    x /= vector_norm(x)
    x = x if x[int(np.argmax(np.abs(x)))] > 0 else -x
    return np.stack([x, y, cross3(x, y)], axis=1)


def _pca_y(centred: F64, toward: F64) -> F64:
    """First principal axis of points less their mean, pointing along ``toward`` (or its
    largest component positive)."""
    _, vecs = np.linalg.eigh(centred.T @ centred)
    y = vecs[:, 2]
    s = y @ toward
    if abs(s) < MIN_ALIGNMENT:
        s = y[int(np.argmax(np.abs(y)))]
    return y if s > 0 else -y


def fit_segment(pts: F64, skel: Skeleton, j: int, shape: Shape, scale: float, *,
                 whole: bool = False) -> Fit:
    """Fit a body to a segment's vertices, in the bone frame for limbs, else the PCA frame.

    ``whole`` bodies (several merged segments) are fitted in their PCA frame to all points.
    """
    kids = np.flatnonzero(np.asarray(skel.parents) == j)
    if whole:
        centroid = pts.mean(axis=0)
        centred = pts - centroid
        return _fit_in_frame(pts, _frame(_pca_y(centred, centroid - skel.positions[j]), centred),
                             shape, scale)
    if len(kids) == 1:
        pts = _limb_core(pts, skel.positions[j], skel.positions[kids[0]])
    centroid = pts.mean(axis=0)
    centred = pts - centroid
    bone = bone_direction(skel, j, centroid)
    toward = bone if bone is not None else centroid - skel.positions[j]
    pca = _fit_in_frame(pts, _frame(_pca_y(centred, toward), centred), shape, scale)
    if bone is None or len(pts) < 4:
        return pca
    limb = _fit_in_frame(pts, _frame(bone, centred), shape, scale)
    is_limb = len(kids) == 1
    slack = LIMB_FRAME_SLACK if is_limb else 1.0
    return limb if limb.volume() <= slack * pca.volume() else pca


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
    rho = row_norms(pts - a - np.outer(t, ab))
    mid = (t > CORE_SPAN[0]) & (t < CORE_SPAN[1])
    if int(mid.sum()) < MIN_CORE_POINTS:
        return pts
    keep = rho <= CORE_RADIUS_FACTOR * quantile(rho[mid], FIT_QUANTILE)
    return pts[keep] if int(keep.sum()) >= MIN_CORE_POINTS else pts


def _fit_in_frame(pts: F64, axes: F64, shape: Shape, scale: float) -> Fit:
    """Robust extent in the given axes, scaled so FIT_QUANTILE of the points are inside."""
    q = pts @ axes
    # np.percentile(q, [p, 100 - p], axis=0), the same numbers
    lo, hi = np.array([quantiles(q[:, k], (EXTENT_PERCENTILE / 100.0,
                                           (100.0 - EXTENT_PERCENTILE) / 100.0))
                       for k in range(3)]).T
    tiny = MIN_SIZE_SHARE * scale
    half = np.maximum((hi - lo) / 2.0, tiny)
    centre_local = (hi + lo) / 2.0
    local = q - centre_local
    size = shape.initial_size(local, half, tiny, FIT_QUANTILE)
    size *= max(quantile(shape.level(size, local), FIT_QUANTILE), EPS)
    size = np.maximum(size, shape.floor_size(tiny))
    return Fit(shape, axes, axes @ centre_local, size, size * MIN_EXTENT_SHARE)


def cover(fits: list[Fit], points: list[F64]) -> None:
    """Grow bodies toward their segment's points that no body contains."""
    allpts = np.vstack(points)
    # faster to build; the held points are those of level <= 1, all well within the ball
    # every tree shape finds
    tree = cKDTree(allpts, balanced_tree=False, compact_nodes=False)
    start = np.cumsum([0] + [len(p) for p in points])
    held = [_held(f, allpts, tree) for f in fits]
    for _ in range(MAX_COVER_ROUNDS):
        inside = np.zeros(len(allpts), bool)
        inside[np.concatenate(held)] = True
        grew = False
        for i, f in enumerate(fits):
            miss = points[i][~inside[start[i]:start[i + 1]]]
            if len(miss) > (1.0 - COVER_QUANTILE) * len(points[i]):
                grow(f, miss)
                held[i] = _held(f, allpts, tree)
                grew = True
        if not grew:
            return


def _held(f: Fit, pts: F64, tree: cKDTree) -> I64:
    """Indices of the points (indexed by ``tree``) inside a body."""
    idx = np.asarray(tree.query_ball_point(f.centre, f.reach() * (1.0 + EPS)), np.int64)
    return idx[f.level(pts[idx]) <= 1.0] if len(idx) else idx


def grow(f: Fit, miss: F64) -> None:
    """Extend a body toward world points (k, 3) outside it, per local axis by their reach."""
    q = (miss - f.centre) @ f.axes
    extent = f.shape.grow_extent(f.size)
    reach = ((q / extent) ** 2).mean(axis=0)
    delta = SHRINK_STEP * extent * reach / max(float(reach.max()), EPS)
    side = np.sign(q).mean(axis=0)
    f.size = f.shape.grow(f.size, delta)
    f.centre = f.centre + f.axes @ (side * delta)


def near_pairs(fits: list[Fit]) -> list[tuple[int, int]]:
    """Pairs (a < b) whose bounding spheres meet."""
    centres = np.array([f.centre for f in fits])
    radii = np.array([f.reach() for f in fits]) * (1.0 + SEPARATION_GAP)
    if len(fits) < 2:
        return []
    tree = cKDTree(centres)
    pairs = tree.query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    if len(pairs) == 0:
        return []
    d = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
    keep = pairs[d <= radii[pairs[:, 0]] + radii[pairs[:, 1]]]
    return sorted((int(min(a, b)), int(max(a, b))) for a, b in keep)


def apart(a: Fit, b: Fit) -> bool:
    """True when each body's surface samples lie outside the other grown by SEPARATION_GAP."""
    lim = 1.0 + SEPARATION_GAP
    return (clear_of(b.shape, b.size, b.centre, b.axes, a.surface(), lim)
            and clear_of(a.shape, a.size, a.centre, a.axes, b.surface(), lim))


def overlap(a: Fit, b: Fit) -> float:
    """Share of PAIR_SAMPLES volume samples of the smaller body inside the other (the count
    over the number, as np.mean of the booleans gives it)."""
    small, big = (a, b) if a.volume() <= b.volume() else (b, a)
    pts = small.volume_points(PAIR_SAMPLES)
    return int(np.count_nonzero(big.inside(pts))) / len(pts)


def overlaps(pairs: list[tuple[Fit, Fit]]) -> list[float]:
    """:func:`overlap` of each pair, the same numbers (see :func:`samples_inside` and
    :func:`inside_many`)."""
    n = PAIR_SAMPLES
    order = [(a, b) if a.volume() <= b.volume() else (b, a) for a, b in pairs]
    pts = samples_inside([small for small, _ in order], n)
    held = inside_many([(big, p) for (_, big), p in zip(order, pts, strict=True)])
    return [int(np.count_nonzero(h)) / n for h in held]


def samples_inside(fits: list[Fit], n: int) -> list[F64]:
    """:meth:`Fit.volume_points` of n points of each body, the same points; placed at once
    when the bodies have one shape."""
    if len({f.shape.kind for f in fits}) != 1:
        return [f.volume_points(n) for f in fits]
    shape = fits[0].shape
    draws = tuple(np.concatenate([d] * len(fits)) for d in shape.lattice_draws(n))
    local = shape.place_many(np.array([f.size for f in fits]), n, draws)
    return [local[k * n:(k + 1) * n] @ f.axes.T + f.centre for k, f in enumerate(fits)]


def inside_many(tests: list[tuple[Fit, F64]]) -> list[NDArray[np.bool_]]:
    """:meth:`Fit.inside` of each (body, world points) test, the same verdicts; the levels of
    all tests at once when the bodies have one shape."""
    if len({f.shape.kind for f, _ in tests}) != 1:
        return [f.inside(p) for f, p in tests]
    near, local = [], []
    for f, p in tests:
        d = p - f.centre
        near.append(within_ball(d, f.reach()))
        local.append(d[near[-1]] @ f.axes)  # as shapes.inside computes them
    counts = np.array([len(k) for k in near])
    held = tests[0][0].shape.levels(np.array([f.size for f, _ in tests]), counts,
                                    np.concatenate(local)) <= 1.0
    out = []
    for (_, p), k, h in zip(tests, near, np.split(held, np.cumsum(counts)[:-1]), strict=True):
        test = np.zeros(len(p), bool)
        test[k] = h
        out.append(test)
    return out
