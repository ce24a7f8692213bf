"""Skin weights by bone heat diffusion (Baran & Popovic 2007, "Pinocchio").

Each bone (parent joint, child joint) is a segment; its heat goes to its proximal joint,
the glTF joint whose rotation moves it (as :attr:`Skeleton.vertex_joint`). A joint with
several children collects the heat of all its bones; leaf joints drive nothing.

For the rigged vertices the weights of joint ``i`` solve the sparse system

    (L + A H) w_i = A H p_i

with ``L`` the cotangent stiffness matrix (cotangents clamped to [0, COT_MAX]: negative ones
to 0, so weights stay in [0, 1] and sum to 1; a sliver's near-zero angle to COT_MAX, whose
cotangent of up to 1e14 would otherwise weld two vertices and stall the iteration), ``A``
the lumped vertex areas, ``H_vv = c / d(v)^2`` for the distance ``d(v)`` to the nearest bone
visible from ``v`` (the segment to the bone's closest point does not cross the surface), and
``p_i(v)`` the share of joint ``i`` among the nearest visible bones (ties split). Vertices
that see no bone get ``H = 0`` and take their weights from their neighbours. ``L`` has no
edges between connected components, so each body diffuses on its own; a body none of whose
vertices sees a bone (or every body, when ray casting is unavailable) ignores visibility and
uses plain nearest-bone heat. So does a vertex with no positive cotangent weight to any
neighbour (no face, or only slivers and obtuse angles), which has no neighbours to take
weights from.

Visibility rays go through the run's shared :class:`~autoragdoll.pipeline.geometry.RigSurface`
when every face is rigged (else through one over all faces: unrigged props and eyes hide
bones too, as they always did). Candidate bones
are tested nearest first, and a farther one only while no nearer one is seen (or it ties).

Up to EXACT_MAX_VERTICES rigged vertices the system is solved exactly (sparse LU, all
columns at once). Larger meshes, where the LU's fill grows faster than the mesh, use
conjugate gradients preconditioned by a symmetric two-grid step: vertices are clustered (a
grid cell's vertices joined by mesh edges inside it, one cluster per COARSE_RATIO vertices
up to COARSE_MAX; vertices whose heat is PIN_SHARE of their diagonal or more stay alone), a
cluster's value is interpolated linearly to its vertices (its own value plus its
least-squares gradient over the linked clusters times the offset from its centre), the
coarse matrix is the Galerkin product ``P^T M P``, factored once, and the step is Jacobi,
coarse correction, Jacobi. The iteration (single precision, or double when the diagonal
peaks above SINGLE_RANGE times its median; a residual in double) starts from the coarse
solution; once every column's preconditioned residual has fallen to PCG_RTOL of its first it
takes one step more along the new direction (no preconditioning after it) and stops (at most
PCG_MAX_STEPS steps); the weights then match the exact solve's to about 0.1-0.3% of a
vertex's weight on average. The coarse solution alone would be off by about 0.5-2%: heat is
weakly screened (``A H`` is ~1e-4 of the diagonal), so a smooth error costs almost no energy
and any coarse operator misplaces it.

Vertices outside ``mesh.rig_mask`` (props, eyes, small parts) move rigidly: each such
connected component gets weight 1 on the proximal joint of the bone nearest to it, or on
the root when the skeleton has no bone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import SuperLU, splu

from autoragdoll.pipeline.geometry import (
    DISTANCE_CHUNK,
    RAY_EPS_REL,
    TINY,
    RigSurface,
    bounds,
    model_size,
    row_mins,
    row_norms,
    row_sums,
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

Work = NDArray[np.floating[Any]]  # the two-grid iteration's arrays (float32, or float64)

SLOTS = 4  # columns of SkinWeights.joints / .weights
HEAT_C = 1.0  # Pinocchio's c in H_vv = c / d^2
CANDIDATE_BONES = 4  # nearest bones tested for visibility per vertex
TIE_RTOL = 1e-3  # bones this close (relatively) to the nearest visible one share p
MIN_DISTANCE_REL = 1e-4  # floor of d(v), relative to the bounding-box diagonal
AREA_FLOOR_REL = 1e-6  # floor of a vertex area, relative to the mean vertex area
MIN_WEIGHT = 1e-3  # weights below this are dropped before renormalising
PRUNE_CHUNK = 65_536  # rows pruned per block
EXACT_MAX_VERTICES = 100_000  # rigged vertices solved exactly; more use the two-grid solve
COARSE_RATIO = 12.0  # rigged vertices per cluster of the two-grid solve
COARSE_MIN = 2_000  # fewest clusters of the two-grid solve
COARSE_MAX = 25_000  # most clusters (their LU's fill grows faster than their count)
CELL_AREA_FACTOR = 1.3  # grid cell area per cluster, in units of surface area per cluster
GRADIENT_RIDGE = 1e-3  # ridge of the interpolation's gradient fit, relative to its trace
JACOBI_OMEGA = 2.0 / 3.0  # damping of the two-grid preconditioner's Jacobi steps
PCG_RTOL = 0.6  # conjugate gradients take one last step at this share of each column's first residual
PCG_MAX_STEPS = 10  # most conjugate-gradient steps
PIN_SHARE = 0.01  # a vertex whose heat is this share of its diagonal is its own cluster
RESIDUAL_COLUMNS = 8  # columns per double product (temporaries under glibc's 32 MB mmap threshold)
SINGLE_RANGE = 1e6  # a diagonal peaking above this times its median is iterated in double
COT_MAX = 100.0  # largest cotangent weight (an angle of 0.57 degrees)
SOLVE_ENTRIES = 5_500_000  # vertices x weight columns iterated together (~130 MB of blocks)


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
    """The k nearest bones of each point, sorted by distance: ids, distances, and the
    parameter along its bone of each one's closest point (see :func:`_closest`)."""
    p = len(points)
    ids = np.empty((p, k), dtype=np.int64)
    dist = np.empty((p, k), dtype=np.float64)
    along = np.empty((p, k), dtype=np.float64)
    for lo in range(0, p, DISTANCE_CHUNK):
        hi = min(lo + DISTANCE_CHUNK, p)
        d, t = segment_params(points[lo:hi], a, b)
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < d.shape[1] else np.tile(
            np.arange(d.shape[1]), (hi - lo, 1))
        order = np.argsort(np.take_along_axis(d, part, axis=1), axis=1, kind="stable")
        sel = np.take_along_axis(part, order, axis=1)
        ids[lo:hi] = sel
        dist[lo:hi] = np.take_along_axis(d, sel, axis=1)
        along[lo:hi] = np.take_along_axis(t, sel, axis=1)
    return ids, dist, along


def _closest(a: F64, b: F64, bone: I64, along: F64) -> F64:
    """(r, 3) points at parameters ``along`` (r,) on bones ``bone`` (r,) from a to b."""
    out: F64 = a[bone] + along[:, None] * (b - a)[bone]
    return out


def _visible(surface: RigSurface, origins: F64, targets: F64, eps: float) -> BoolA:
    """(r,) True where the segment origin -> target does not cross the surface."""
    delta = targets - origins
    length = row_norms(delta)
    out = np.ones(len(origins), dtype=bool)
    idx = np.flatnonzero(length > 2.0 * eps)
    if len(idx) == 0:
        return out
    direction = delta[idx] / length[idx, None]
    start = origins[idx] + eps * direction
    reach = length[idx] - 2.0 * eps
    out[idx[surface.occluded(start, direction, reach)]] = False
    return out


def _visibility(surface: RigSurface, verts: F64, dist: F64, ids: I64, along: F64, a: F64,
                b: F64, eps: float, dmin: float) -> BoolA:
    """(p, k) visibility of each candidate bone's closest point, nearest candidates first.

    Candidate c is tested only where no nearer candidate is seen or where it ties with the
    nearest seen one (the only candidates :func:`_heat_sources` reads); the others stay
    False, which is what they would be read as.
    """
    p, k = dist.shape
    vis = np.zeros((p, k), dtype=bool)
    best = np.full(p, np.inf)
    for c in range(k):
        need = np.flatnonzero(~np.isfinite(best) | (dist[:, c] <= best * (1.0 + TIE_RTOL)
                                                     + dmin * TIE_RTOL))
        if len(need) == 0:
            break
        seen = _visible(surface, verts[need], _closest(a, b, ids[need, c], along[need, c]), eps)
        vis[need, c] = seen
        hit = need[seen]
        best[hit] = np.minimum(best[hit], dist[hit, c])
    return vis


def _heat_sources(
    dist: F64, ids: I64, visible: BoolA, bone_driver: I64, n_drivers: int, dmin: float
) -> tuple[F64, F64]:
    """H (p,) and p (p, j): heat and joint share of the nearest visible bones (ties split)."""
    masked = np.where(visible, dist, np.inf)
    best = row_mins(masked)
    seen = np.isfinite(best)
    tie = visible & (masked <= best[:, None] * (1.0 + TIE_RTOL) + dmin * TIE_RTOL)
    share = tie / np.maximum(row_sums(tie.astype(np.int64)), 1)[:, None]
    # summed in order like np.add.at, over the tied candidates only (the rest add 0)
    row, col = np.nonzero(tie)
    cell = row * n_drivers + bone_driver[ids[row, col]]
    summed = np.bincount(cell, weights=share[row, col], minlength=len(ids) * n_drivers)
    target: F64 = np.asarray(summed, np.float64).reshape(len(ids), n_drivers)
    heat = np.where(seen, HEAT_C / np.maximum(np.where(seen, best, 1.0), dmin) ** 2, 0.0)
    return heat, target


def cotangent_stiffness(verts: F64, faces: I64) -> tuple[sp.csr_matrix, F64]:
    """Cotangent stiffness matrix (n, n) with cotangents clamped to [0, COT_MAX], and vertex
    areas (n,)."""
    off, degree, area = _cotangent_parts(verts, faces)
    return (sp.diags(degree) - off).tocsr(), area


def _cotangent_parts(verts: F64, faces: I64) -> tuple[sp.csr_matrix, F64, F64]:
    """The stiffness matrix's off-diagonal weights (n, n, positive), its diagonal (n,: their
    row sums) and the vertex areas (n,).

    One coordinate plane at a time (no (m, 3, 3) corners), with the sums ``cross_rows``,
    ``np.linalg.norm`` and ``np.einsum`` make.
    """
    n = len(verts)
    coord = [np.ascontiguousarray(verts[:, k]) for k in range(3)]
    corner = [[x[faces[:, c]] for x in coord] for c in range(3)]  # corner[c][k]: (m,)
    double_area = _double_areas(corner)  # |e1 x e2|, twice the face area
    positive = double_area > 0.0
    safe = np.where(positive, double_area, 1.0)
    # the angle at corner c faces the edge joining corners c+1 and c+2
    w = np.concatenate([_half_cotangents(corner, c, positive, safe) for c in range(3)])
    del corner, safe
    index = np.int32 if n < 2**31 else np.int64  # what scipy would index with anyway
    i = np.concatenate([faces[:, (c + 1) % 3] for c in range(3)]).astype(index)
    j = np.concatenate([faces[:, (c + 2) % 3] for c in range(3)]).astype(index)
    off = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n))
    del i, j, w
    degree = np.asarray(off.sum(axis=1), np.float64).ravel()
    double_area *= 0.5
    double_area /= 3.0  # (0.5 * |e1 x e2|) / 3, a third of the face area
    area = np.bincount(faces.ravel(), weights=np.repeat(double_area, 3), minlength=n)
    return off, degree, np.asarray(area, np.float64)


def _double_areas(corner: list[list[F64]]) -> F64:
    """(m,) |e1 x e2| of each face's edges from corner 0, as ``norm(cross_rows(e1, e2))``."""
    e1 = [corner[1][k] - corner[0][k] for k in range(3)]
    e2 = [corner[2][k] - corner[0][k] for k in range(3)]
    out = np.zeros_like(e1[0])
    for p, q in ((1, 2), (2, 0), (0, 1)):
        part = e1[p] * e2[q]
        part -= e1[q] * e2[p]
        part *= part
        out += part
    return np.sqrt(out, out=out)


def _half_cotangents(corner: list[list[F64]], c: int, positive: BoolA, safe: F64) -> F64:
    """(m,) half the cotangent, clamped to [0, COT_MAX], of each face's angle at corner ``c``
    (0 on faces without area); the dot product summed as ``np.einsum("fk,fk->f")`` sums it."""
    e1 = [corner[(c + 1) % 3][k] - corner[c][k] for k in range(3)]
    e2 = [corner[(c + 2) % 3][k] - corner[c][k] for k in range(3)]
    for k in range(3):
        e1[k] *= e2[k]
    dot = e1[0]
    dot += e1[2]
    dot += e1[1]
    dot /= safe
    dot[~positive] = 0.0
    np.clip(dot, 0.0, COT_MAX, out=dot)
    dot *= 0.5
    return dot


def _heat_weights(mesh: Mesh, rig: BoolA, a: F64, b: F64, bone_driver: I64, n_drivers: int,
                  surface: RigSurface, report: Progress) -> F64:
    """Dense (r, j) diffused weights of the rigged vertices."""
    faces, kept = submesh(np.asarray(mesh.faces, dtype=np.int64), rig)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    verts = verts if len(kept) == len(verts) else verts[kept]
    diag = model_size(mesh.vertices)
    dmin = MIN_DISTANCE_REL * diag
    k = min(CANDIDATE_BONES, len(a))
    ids, dist, along = _nearest_bones(verts, a, b, k)
    report(0.15)
    visible = _visibility(surface, verts, dist, ids, along, a, b, RAY_EPS_REL * diag, dmin)
    report(0.45)
    component = np.asarray(mesh.component, dtype=np.int64)[kept]
    visible = _blind_components_see_all(visible, component)
    off, degree, area = _cotangent_parts(verts, faces)
    visible[degree <= 0.0] = True  # no neighbour to take weights from
    heat, target = _heat_sources(dist, ids, visible, bone_driver, n_drivers, dmin)
    del ids, dist, along, visible
    area = np.maximum(area, AREA_FLOOR_REL * max(float(area.mean()), TINY))
    # stiffness plus heat, in one sum: off has no diagonal (a face with a repeated corner
    # has no area, so no weight), so each entry is the value (L + A H) had summed in two
    system = (sp.diags(degree + area * heat) - off).tocsr()
    del off
    target *= (area * heat)[:, None]  # the right-hand side, in place
    rhs = target
    report(0.55)
    if len(verts) <= EXACT_MAX_VERTICES:
        return _solve_exact(system, rhs)
    return _solve_two_level(system, rhs, verts, area, area * heat)


def _solve_exact(system: sp.csr_matrix, rhs: F64) -> F64:
    """Sparse LU solve of the symmetric positive definite system, every column at once."""
    return np.asarray(_factor(system.tocsc()).solve(rhs), dtype=np.float64)


def _clusters(verts: F64, edges: I64, area: F64, alone: BoolA, target: int) -> I64:
    """(n,) cluster label of each vertex: a grid cell's vertices joined by edges inside it,
    about ``target`` of them; vertices in ``alone`` are clusters of their own.

    Touching parts (two legs, a shell's two sides) never share a cluster unless an edge
    joins them within the cell.
    """
    n = len(verts)
    cell = max(float(np.sqrt(CELL_AREA_FACTOR * area.sum() / max(target, 1))), TINY)
    key = np.floor((verts - bounds(verts)[0]) / cell).astype(np.int64)
    flat = (key[:, 0] * (key[:, 1].max() + 1) + key[:, 1]) * (key[:, 2].max() + 1) + key[:, 2]
    inner = edges[(flat[edges[:, 0]] == flat[edges[:, 1]]) & ~alone[edges[:, 0]]
                  & ~alone[edges[:, 1]]]
    graph = sp.csr_matrix((np.ones(len(inner)), (inner[:, 0], inner[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return np.asarray(label, np.int64)


def _solve_two_level(system: sp.csr_matrix, rhs: F64, verts: F64, area: F64,
                     heat_mass: F64) -> F64:
    """Conjugate gradients preconditioned by a symmetric two-grid step, from the coarse
    solution, per block of columns (memory bounded; the answer overwrites ``rhs``);
    deterministic."""
    edges = _upper_edges(system)
    diagonal = system.diagonal()
    label = _clusters(verts, edges, area, heat_mass > PIN_SHARE * diagonal,
                      int(np.clip(len(verts) / COARSE_RATIO, COARSE_MIN, COARSE_MAX)))
    # the preconditioner and the iteration run in single precision unless the diagonal
    # peaks above SINGLE_RANGE times its median; the residual the iteration starts from,
    # and the sum it ends with, in double
    work = np.float32 if diagonal.max() <= SINGLE_RANGE * np.median(diagonal) else np.float64
    prolong = _linear_prolongation(label, verts, area, edges).astype(work)
    del edges, label
    a32 = system.astype(work)
    try:
        coarse = _factor((prolong.T.tocsr() @ (a32 @ prolong)).tocsc())
    except RuntimeError:  # a singular coarse matrix (degenerate clusters): solve exactly
        return _solve_exact(system, rhs)
    restrict = prolong.T  # a CSC view: the same sums as its CSR copy, faster
    inv_diag = (JACOBI_OMEGA / diagonal).astype(work)[:, None]

    def residual(r: Work, z: Work) -> Work:
        """r - M z, in a new array."""
        out = a32 @ z
        np.subtract(r, out, out=out)
        return np.asarray(out, dtype=work)

    def correct(r: Work) -> Work:
        """The coarse-grid correction P Ac^-1 P^T r."""
        return np.asarray(prolong @ coarse.solve(restrict @ r), dtype=work)

    def precondition(r: Work) -> Work:
        """Jacobi, coarse correction, Jacobi."""
        z = inv_diag * r
        z += correct(residual(r, z))
        rest = residual(r, z)
        rest *= inv_diag
        z += rest
        return np.asarray(z, dtype=work)

    columns = rhs.shape[1]
    blocks = -(-columns // max(1, SOLVE_ENTRIES // max(len(verts), 1)))
    block = -(-columns // max(blocks, 1))  # as even as the memory bound allows
    for lo in range(0, columns, block):  # each block's answer replaces its right-hand side
        _pcg(system, a32, rhs[:, lo:lo + block], correct, precondition)
    return rhs


def _pcg(system: sp.csr_matrix, a32: sp.csr_matrix, out: F64,
         correct: Callable[[Work], Work], precondition: Callable[[Work], Work]) -> None:
    """Preconditioned conjugate gradients on the columns of ``out`` (right-hand sides,
    overwritten by the answers), from the coarse solution, until every column's
    preconditioned residual is PCG_RTOL of its first, then one step more along the new
    direction (its preconditioned residual is already made; at most PCG_MAX_STEPS)."""
    work = a32.dtype
    x0 = correct(out.astype(work))
    for lo in range(0, out.shape[1], RESIDUAL_COLUMNS):  # b - M x0 in double, in place
        out[:, lo:lo + RESIDUAL_COLUMNS] -= system @ x0[:, lo:lo + RESIDUAL_COLUMNS].astype(np.float64)
    r = out.astype(work)
    x = out  # the answer is summed over the right-hand side, in double
    x[...] = x0
    del x0
    z = precondition(r)
    d = z.copy()
    rz = np.einsum("ij,ij->j", r, z, dtype=np.float64)
    stop = PCG_RTOL**2 * rz
    last = False
    for _ in range(PCG_MAX_STEPS):
        q = a32 @ d
        alpha = _ratio(rz, np.einsum("ij,ij->j", d, q, dtype=np.float64)).astype(work)
        if not last:  # the residual of the last step is never read
            q *= alpha
            r -= q
        np.multiply(d, alpha, out=q)
        x += q
        del q
        if last:
            break
        z = precondition(r)
        rz_next = np.einsum("ij,ij->j", r, z, dtype=np.float64)
        last = bool((rz_next <= stop).all())
        d *= _ratio(rz_next, rz).astype(work)
        d += z
        rz = rz_next


def _upper_edges(system: sp.csr_matrix) -> I64:
    """(m, 2) the (row, column) pairs above the diagonal of a sparse matrix, in row order
    (each edge of a symmetric one once)."""
    rows = np.repeat(np.arange(system.shape[0], dtype=system.indices.dtype), np.diff(system.indptr))
    above = system.indices > rows
    return np.stack([rows[above], system.indices[above]], axis=1).astype(np.int64)


def _ratio(num: F64, den: F64) -> F64:
    """num / den per column, 0 where den is 0 (a column already solved)."""
    return np.divide(num, den, out=np.zeros_like(num), where=den != 0.0)


def _factor(matrix: sp.csc_matrix) -> SuperLU:
    """Sparse LU of a symmetric positive definite matrix (diagonal pivots)."""
    return splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})


def _linear_prolongation(label: I64, verts: F64, area: F64, edges: I64) -> sp.csr_matrix:
    """(n, c) interpolation of cluster values: at each vertex, its cluster's value plus the
    cluster's least-squares gradient (over the clusters an edge links it to) times the
    vertex's offset from the cluster's area centre. Rows sum to 1: constants and locally
    linear fields are reproduced."""
    n, c = len(verts), int(label.max()) + 1
    mass = np.maximum(np.bincount(label, weights=area, minlength=c), TINY)
    centre = np.stack([np.bincount(label, weights=area * verts[:, k], minlength=c)
                       for k in range(3)], axis=1) / mass[:, None]
    li, lj = label[edges[:, 0]], label[edges[:, 1]]
    cut = li != lj
    links = sp.csr_matrix((np.ones(2 * int(cut.sum()), bool),  # only its pattern is read
                           (np.concatenate([li[cut], lj[cut]]), np.concatenate([lj[cut], li[cut]]))),
                          shape=(c, c))
    links.sum_duplicates()
    ptr, other = links.indptr, links.indices
    degree = np.diff(ptr)
    owner = np.repeat(np.arange(c), degree)
    step = centre[other] - centre[owner]
    moment = np.stack([np.bincount(owner, weights=step[:, p] * step[:, q], minlength=c)
                       for p in range(3) for q in range(3)], axis=1).reshape(c, 3, 3)
    trace = np.trace(moment, axis1=1, axis2=2)
    moment += (GRADIENT_RIDGE * trace + (trace <= 0.0))[:, None, None] * np.eye(3)
    # the weight of link (A, B) at a vertex of A is offset . M_A^-1 step_AB
    lever = np.einsum("lij,lj->li", np.linalg.inv(moment)[owner], step)
    count = degree[label]
    rows = np.repeat(np.arange(n), count)
    slot = np.arange(len(rows)) + np.repeat(ptr[label] - (np.cumsum(count) - count), count)
    coef = np.empty(len(rows))
    for k in range(3):  # offset . lever, one coordinate at a time (1-D gathers)
        part = (verts[:, k] - centre[label, k])[rows]
        part *= np.ascontiguousarray(lever[:, k])[slot]
        if k == 0:
            coef = part
        else:
            coef += part
    # each row: the links' coefficients, then the own cluster's (rows sum to 1)
    index = np.int32 if max(n, c, len(rows) + n) < 2**31 else np.int64
    indptr = np.concatenate([[0], np.cumsum(count + 1)]).astype(index)
    own = np.asarray(indptr[1:] - 1, np.intp)
    data = np.empty(int(indptr[-1]))
    indices = np.empty(int(indptr[-1]), dtype=index)
    linked = np.ones(int(indptr[-1]), dtype=bool)
    linked[own] = False
    data[linked], indices[linked] = coef, other[slot]
    data[own], indices[own] = 1.0 - np.bincount(rows, weights=coef, minlength=n), label
    return sp.csr_matrix((data, indices, indptr), shape=(n, c))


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
    clean = np.maximum(dense, 0.0)  # NaN stays NaN, +inf stays +inf: both become 0
    clean[~np.isfinite(clean)] = 0.0
    top, w = _largest(clean, k)
    w = np.where(w >= MIN_WEIGHT * w[:, :1], w, 0.0)
    total = row_sums(w)[:, None]
    lost = total[:, 0] <= 0.0
    w[lost, 0], total[lost] = 1.0, 1.0
    w = w / total
    joints = np.zeros((n, SLOTS), dtype=np.int64)
    weights = np.zeros((n, SLOTS), dtype=np.float64)
    joints[:, :k] = np.where(w > 0.0, top, 0)
    weights[:, :k] = w
    return joints, weights


def _largest(values: F64, k: int) -> tuple[I64, F64]:
    """Columns (n, k) and values of each row's k largest entries, largest first, ties to
    the lower column (the order of a stable sort); ``values`` is overwritten."""
    rows = np.arange(len(values))
    top = np.empty((len(values), k), dtype=np.int64)
    out = np.empty((len(values), k), dtype=np.float64)
    for c in range(k):  # k argmax passes: cheaper than sorting every row for k <= SLOTS
        top[:, c] = np.argmax(values, axis=1)
        out[:, c] = values[rows, top[:, c]]
        values[rows, top[:, c]] = -np.inf
    return top, out
