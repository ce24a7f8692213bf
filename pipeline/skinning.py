"""Skin weights by bone heat diffusion (Baran & Popovic 2007, "Pinocchio").

Each bone (parent joint, child joint) is a segment; its heat goes to its proximal joint,
the glTF joint whose rotation moves it (as :attr:`Skeleton.vertex_joint`). A joint with
several children collects the heat of all its bones; leaf joints drive nothing.

For the rigged vertices the weights of joint ``i`` solve the sparse system

    (L + A H) w_i = A H p_i

with ``L`` the cotangent stiffness matrix (negative cotangents clamped to 0, so weights
stay in [0, 1] and sum to 1), ``A`` the lumped vertex areas, ``H_vv = c / d(v)^2`` for
the distance ``d(v)`` to the nearest bone visible from ``v`` (the segment to the bone's
closest point does not cross the surface), and ``p_i(v)`` the share of joint ``i`` among
the nearest visible bones (ties split). Vertices that see no bone get ``H = 0`` and take
their weights from their neighbours. ``L`` has no edges between connected components, so
each body diffuses on its own; a body none of whose vertices sees a bone (or every body,
when ray casting is unavailable) ignores visibility and uses plain nearest-bone heat.

Visibility rays go through the run's shared :class:`~autoragdoll.pipeline.geometry.RigSurface`
when every face is rigged (else through one over all faces: unrigged props and eyes hide
bones too, as they always did). Candidate bones
are tested nearest first, and a farther one only while no nearer one is seen (or it ties).

Bodies with up to EXACT_MAX_VERTICES rigged vertices are solved exactly (sparse LU). Larger
ones use a two-level solve: vertices are aggregated (a grid cell's vertices joined by mesh
edges inside it, about COARSE_VERTICES aggregates), the system is restricted by a smoothed-
aggregation prolongation P (``P^T M P x_c = P^T b``), solved exactly there, prolonged, and
smoothed by Jacobi steps on the full system; cost then grows linearly with the mesh.

Vertices outside ``mesh.rig_mask`` (props, eyes, small parts) move rigidly: each such
connected component gets weight 1 on the proximal joint of the bone nearest to it, or on
the root when the skeleton has no bone.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from autoragdoll.pipeline.geometry import (
    DISTANCE_CHUNK,
    RAY_EPS_REL,
    TINY,
    RigSurface,
    cross_rows,
    model_size,
    segment_params,
    submesh,
)
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import (
    F64,
    I64,
    BoolA,
    Mesh,
    Progress,
    Skeleton,
    SkinWeights,
    frozen_array,
)

SLOTS = 4  # columns of SkinWeights.joints / .weights
HEAT_C = 1.0  # Pinocchio's c in H_vv = c / d^2
CANDIDATE_BONES = 4  # nearest bones tested for visibility per vertex
TIE_RTOL = 1e-3  # bones this close (relatively) to the nearest visible one share p
MIN_DISTANCE_REL = 1e-4  # floor of d(v), relative to the bounding-box diagonal
AREA_FLOOR_REL = 1e-6  # floor of a vertex area, relative to the mean vertex area
MIN_WEIGHT = 1e-3  # weights below this are dropped before renormalising
PRUNE_CHUNK = 65_536  # rows pruned per block
EXACT_MAX_VERTICES = 250_000  # rigged vertices solved exactly; more use the two-level solve
COARSE_VERTICES = 45_000  # aggregates the two-level solve aims at
JACOBI_OMEGA = 2.0 / 3.0  # damping of the prolongation smoother and the Jacobi steps
SMOOTH_STEPS = 2  # Jacobi steps on the full system after the coarse solve
SMOOTH_BLOCK = 4  # weight columns smoothed together
PROLONG_STEPS = 2  # Jacobi smoothings of the piecewise-constant prolongation


def run(mesh: Mesh, skel: Skeleton, *, options: PipelineOptions,
        surface: RigSurface | None = None, progress: Progress | None = None) -> SkinWeights:
    """Per-vertex weights on at most ``options.max_influences`` joints, rows summing to 1.

    ``surface`` is the run's shared ray index (built when absent); ``progress(f)`` is called
    with the finished share of the stage and may raise to stop it.
    """
    report = progress or (lambda f: None)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    n = len(verts)
    bones = skel.bones
    if len(bones) == 0:
        return _single_joint(n, skel.root)
    a = np.asarray(skel.positions, dtype=np.float64)[bones[:, 0]]
    b = np.asarray(skel.positions, dtype=np.float64)[bones[:, 1]]
    drivers, bone_driver = np.unique(bones[:, 0], return_inverse=True)
    rig = np.asarray(mesh.rig_mask, dtype=bool)
    if rig.all():  # the solve's own array, no (n, j) copy
        dense = _heat_weights(mesh, rig, a, b, bone_driver, len(drivers), _occluders(mesh, surface),
                              report)
    else:
        dense = np.zeros((n, len(drivers)), dtype=np.float64)
        if rig.any():
            rays = _occluders(mesh, surface)
            dense[rig] = _heat_weights(mesh, rig, a, b, bone_driver, len(drivers), rays, report)
        dense[~rig] = _rigid_weights(mesh, ~rig, a, b, bone_driver, len(drivers))
    slot = np.empty((n, SLOTS), np.int64)
    weights = np.empty((n, SLOTS), np.float64)
    for lo in range(0, n, PRUNE_CHUNK):  # row blocks: no (n, j) temporaries
        slot[lo:lo + PRUNE_CHUNK], weights[lo:lo + PRUNE_CHUNK] = _prune(
            dense[lo:lo + PRUNE_CHUNK], options.max_influences)
    del dense
    joints = np.where(weights > 0.0, drivers[slot], 0)
    report(1.0)
    return SkinWeights(joints=frozen_array(joints, np.int64), weights=frozen_array(weights, np.float64))


def _occluders(mesh: Mesh, surface: RigSurface | None) -> RigSurface:
    """The ray index visibility is tested against: every face of the mesh, so that unrigged
    parts (props, eyes) still hide bones as solid surfaces do. That is the run's shared
    index when every face is rigged; a mesh with unrigged faces gets a second one."""
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    if surface is not None and surface.every_face == len(faces):
        return surface
    return RigSurface.over(mesh, faces)


def _single_joint(n: int, root: int) -> SkinWeights:
    """Every vertex fully on ``root`` (a skeleton without bones)."""
    joints = np.zeros((n, SLOTS), dtype=np.int64)
    weights = np.zeros((n, SLOTS), dtype=np.float64)
    joints[:, 0], weights[:, 0] = root, 1.0
    return SkinWeights(joints=frozen_array(joints), weights=frozen_array(weights))


def _nearest_bones(points: F64, a: F64, b: F64, k: int) -> tuple[I64, F64, F64]:
    """The k nearest bones of each point, sorted by distance: ids, distances, closest points."""
    p = len(points)
    ids = np.empty((p, k), dtype=np.int64)
    dist = np.empty((p, k), dtype=np.float64)
    near = np.empty((p, k, 3), dtype=np.float64)
    for lo in range(0, p, DISTANCE_CHUNK):
        hi = min(lo + DISTANCE_CHUNK, p)
        d, t = segment_params(points[lo:hi], a, b)
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < d.shape[1] else np.tile(
            np.arange(d.shape[1]), (hi - lo, 1))
        order = np.argsort(np.take_along_axis(d, part, axis=1), axis=1, kind="stable")
        sel = np.take_along_axis(part, order, axis=1)
        ids[lo:hi] = sel
        dist[lo:hi] = np.take_along_axis(d, sel, axis=1)
        near[lo:hi] = a[sel] + np.take_along_axis(t, sel, axis=1)[..., None] * (b - a)[sel]
    return ids, dist, near


def _visible(surface: RigSurface, origins: F64, targets: F64, eps: float) -> BoolA:
    """(r,) True where the segment origin -> target does not cross the surface."""
    delta = targets - origins
    length = np.linalg.norm(delta, axis=1)
    out = np.ones(len(origins), dtype=bool)
    idx = np.flatnonzero(length > 2.0 * eps)
    if len(idx) == 0:
        return out
    direction = delta[idx] / length[idx, None]
    start = origins[idx] + eps * direction
    reach = length[idx] - 2.0 * eps
    out[idx[surface.occluded(start, direction, reach)]] = False
    return out


def _visibility(surface: RigSurface, verts: F64, dist: F64, near: F64, eps: float, dmin: float
                ) -> BoolA:
    """(p, k) visibility of each candidate bone's closest point, nearest candidates first.

    Candidate c is tested only where no nearer candidate is seen or where it ties with the
    nearest seen one (the only candidates :func:`_heat_sources` reads); the others stay
    False, which is what they would be read as.
    """
    p, k = near.shape[:2]
    vis = np.zeros((p, k), dtype=bool)
    best = np.full(p, np.inf)
    for c in range(k):
        need = np.flatnonzero(~np.isfinite(best) | (dist[:, c] <= best * (1.0 + TIE_RTOL)
                                                     + dmin * TIE_RTOL))
        if len(need) == 0:
            break
        seen = _visible(surface, verts[need], near[need, c], eps)
        vis[need, c] = seen
        hit = need[seen]
        best[hit] = np.minimum(best[hit], dist[hit, c])
    return vis


def _heat_sources(
    dist: F64, ids: I64, visible: BoolA, bone_driver: I64, n_drivers: int, dmin: float
) -> tuple[F64, F64]:
    """H (p,) and p (p, j): heat and joint share of the nearest visible bones (ties split)."""
    masked = np.where(visible, dist, np.inf)
    best = masked.min(axis=1)
    seen = np.isfinite(best)
    tie = visible & (masked <= best[:, None] * (1.0 + TIE_RTOL) + dmin * TIE_RTOL)
    share = tie / np.maximum(tie.sum(axis=1, keepdims=True), 1)
    rows = np.repeat(np.arange(len(ids)), ids.shape[1])
    target = np.zeros((len(ids), n_drivers), dtype=np.float64)
    np.add.at(target, (rows, bone_driver[ids].ravel()), share.ravel())
    heat = np.where(seen, HEAT_C / np.maximum(np.where(seen, best, 1.0), dmin) ** 2, 0.0)
    return heat, target


def cotangent_stiffness(verts: F64, faces: I64) -> tuple[sp.csr_matrix, F64]:
    """Cotangent stiffness matrix (n, n) with cotangents clamped >= 0, and vertex areas (n,)."""
    n = len(verts)
    tri = verts[faces]
    # |e1 x e2| is twice the face area at every corner
    double_area = np.linalg.norm(cross_rows(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    safe = np.where(double_area > 0.0, double_area, 1.0)
    cot = np.zeros((len(faces), 3), dtype=np.float64)
    for c in range(3):
        e1 = tri[:, (c + 1) % 3] - tri[:, c]
        e2 = tri[:, (c + 2) % 3] - tri[:, c]
        cot[:, c] = np.where(double_area > 0.0, np.einsum("fk,fk->f", e1, e2) / safe, 0.0)
    cot = np.clip(cot, 0.0, None)
    del tri, e1, e2, safe
    # the angle at corner c faces the edge joining corners c+1 and c+2
    index = np.int32 if n < 2**31 else np.int64  # what scipy would index with anyway
    i = np.concatenate([faces[:, (c + 1) % 3] for c in range(3)]).astype(index)
    j = np.concatenate([faces[:, (c + 2) % 3] for c in range(3)]).astype(index)
    w = 0.5 * cot.T.ravel()
    del cot
    off = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n))
    del i, j, w
    stiffness = sp.diags(np.asarray(off.sum(axis=1)).ravel()) - off
    area = np.bincount(faces.ravel(), weights=np.repeat(0.5 * double_area / 3.0, 3),
                       minlength=n).astype(np.float64)
    return stiffness.tocsr(), area


def _heat_weights(mesh: Mesh, rig: BoolA, a: F64, b: F64, bone_driver: I64, n_drivers: int,
                  surface: RigSurface, report: Progress) -> F64:
    """Dense (r, j) diffused weights of the rigged vertices."""
    faces, kept = submesh(np.asarray(mesh.faces, dtype=np.int64), rig)
    verts = np.asarray(mesh.vertices, dtype=np.float64)[kept]
    diag = model_size(mesh.vertices)
    dmin = MIN_DISTANCE_REL * diag
    k = min(CANDIDATE_BONES, len(a))
    ids, dist, near = _nearest_bones(verts, a, b, k)
    report(0.15)
    visible = _visibility(surface, verts, dist, near, RAY_EPS_REL * diag, dmin)
    report(0.45)
    component = np.asarray(mesh.component, dtype=np.int64)[kept]
    visible = _blind_components_see_all(visible, component)
    heat, target = _heat_sources(dist, ids, visible, bone_driver, n_drivers, dmin)
    del ids, dist, near, visible
    stiffness, area = cotangent_stiffness(verts, faces)
    area = np.maximum(area, AREA_FLOOR_REL * max(float(area.mean()), TINY))
    system = (stiffness + sp.diags(area * heat)).tocsc()
    del stiffness
    target *= (area * heat)[:, None]  # the right-hand side, in place
    rhs = target
    report(0.55)
    if len(verts) <= EXACT_MAX_VERTICES:
        return _solve_exact(system, rhs)
    return _solve_two_level(system, rhs, verts, faces, report)


def _solve_exact(system: sp.csc_matrix, rhs: F64) -> F64:
    """Sparse LU solve of the symmetric positive definite system, every column at once."""
    solve = splu(system, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                 options={"SymmetricMode": True})
    return np.asarray(solve.solve(rhs), dtype=np.float64)


def _aggregates(verts: F64, faces: I64, target: int) -> I64:
    """(n,) aggregate label of each vertex: a grid cell's vertices joined by edges inside it.

    The cell is sized for about ``target`` aggregates; touching parts (two legs, a shell's
    two sides) never share an aggregate unless an edge joins them within the cell.
    """
    n = len(verts)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo = verts.min(axis=0)
    length = float(np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1).mean())
    cell = max(length * np.sqrt(n / max(target, 1)), TINY)
    label = _cell_components(verts - lo, edges, cell)
    count = int(label.max()) + 1
    if count < 0.8 * target:  # aggregates scale as cell^-2 on a surface: one correction
        label = _cell_components(verts - lo, edges, cell * np.sqrt(count / target))
    return label


def _cell_components(verts: F64, edges: I64, cell: float) -> I64:
    """(n,) label: connected components of the edges whose two ends share a grid cell."""
    n = len(verts)
    key = np.floor(verts / cell).astype(np.int64)
    flat = (key[:, 0] * (key[:, 1].max() + 1) + key[:, 1]) * (key[:, 2].max() + 1) + key[:, 2]
    inner = edges[flat[edges[:, 0]] == flat[edges[:, 1]]]
    graph = sp.coo_matrix((np.ones(len(inner)), (inner[:, 0], inner[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return np.asarray(label, np.int64)


def _solve_two_level(system: sp.csc_matrix, rhs: F64, verts: F64, faces: I64,
                     report: Progress) -> F64:
    """Smoothed-aggregation coarse solve, prolonged and Jacobi-smoothed on the full system."""
    a = system.tocsr()
    label = _aggregates(verts, faces, COARSE_VERTICES)
    n, c = len(verts), int(label.max()) + 1
    tentative = sp.csr_matrix((np.ones(n), (np.arange(n), label)), shape=(n, c))
    inv_diag = 1.0 / np.maximum(a.diagonal(), TINY)
    prolong = tentative.tocsr()
    for _ in range(PROLONG_STEPS):
        prolong = (prolong - JACOBI_OMEGA * sp.diags(inv_diag) @ (a @ prolong)).tocsr()
    coarse = (prolong.T @ a @ prolong).tocsc()
    report(0.7)
    x = prolong @ _solve_exact(coarse, prolong.T @ rhs)
    report(0.85)
    for lo in range(0, x.shape[1], SMOOTH_BLOCK):  # columns are independent: bounded memory
        cols = slice(lo, lo + SMOOTH_BLOCK)
        for _ in range(SMOOTH_STEPS):
            x[:, cols] += JACOBI_OMEGA * inv_diag[:, None] * (rhs[:, cols] - a @ x[:, cols])
    return np.asarray(x, dtype=np.float64)


def _blind_components_see_all(visible: BoolA, component: I64) -> BoolA:
    """Mark every candidate visible in components where no vertex sees any bone."""
    _, label = np.unique(component, return_inverse=True)
    sees = np.bincount(label, weights=visible.any(axis=1).astype(np.float64)) > 0
    out = visible.copy()
    out[~sees[label]] = True
    return out


def _rigid_weights(
    mesh: Mesh, free: BoolA, a: F64, b: F64, bone_driver: I64, n_drivers: int
) -> F64:
    """Dense (f, j) weights of unrigged vertices: each component on its nearest bone's joint."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)[free]
    _, label = np.unique(np.asarray(mesh.component)[free], return_inverse=True)
    ids, dist, _ = _nearest_bones(verts, a, b, 1)
    best = np.full(label.max() + 1, np.inf)
    np.minimum.at(best, label, dist[:, 0])
    is_best = dist[:, 0] <= best[label]
    owner = np.zeros(len(best), dtype=np.int64)
    owner[label[is_best][::-1]] = ids[is_best, 0][::-1]  # first nearest vertex wins
    out = np.zeros((len(verts), n_drivers), dtype=np.float64)
    out[np.arange(len(verts)), bone_driver[owner[label]]] = 1.0
    return out


def _prune(dense: F64, max_influences: int) -> tuple[I64, F64]:
    """Top ``max_influences`` columns per row, tiny ones dropped, renormalised; padded to SLOTS."""
    n, j = dense.shape
    k = min(max_influences, j, SLOTS)
    clean = np.where(np.isfinite(dense), np.clip(dense, 0.0, None), 0.0)
    top = np.argsort(-clean, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(clean, top, axis=1)
    w = np.where(w >= MIN_WEIGHT * w[:, :1], w, 0.0)
    total = w.sum(axis=1, keepdims=True)
    lost = total[:, 0] <= 0.0
    w[lost, 0], total[lost] = 1.0, 1.0
    w = w / total
    joints = np.zeros((n, SLOTS), dtype=np.int64)
    weights = np.zeros((n, SLOTS), dtype=np.float64)
    joints[:, :k] = np.where(w > 0.0, top, 0)
    weights[:, :k] = w
    return joints, weights
