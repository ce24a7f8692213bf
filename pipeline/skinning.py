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

Vertices outside ``mesh.rig_mask`` (props, eyes, small parts) move rigidly: each such
connected component gets weight 1 on the proximal joint of the bone nearest to it, or on
the root when the skeleton has no bone.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.linalg import splu

from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import F64, I64, BoolA, Mesh, Skeleton, SkinWeights, frozen_array

SLOTS = 4  # columns of SkinWeights.joints / .weights
HEAT_C = 1.0  # Pinocchio's c in H_vv = c / d^2
CANDIDATE_BONES = 4  # nearest bones tested for visibility per vertex
TIE_RTOL = 1e-3  # bones this close (relatively) to the nearest visible one share p
MIN_DISTANCE_REL = 1e-4  # floor of d(v), relative to the bounding-box diagonal
RAY_EPS_REL = 1e-4  # ray start offset and end slack, relative to the diagonal
AREA_FLOOR_REL = 1e-6  # floor of a vertex area, relative to the mean vertex area
MIN_WEIGHT = 1e-3  # weights below this are dropped before renormalising
DISTANCE_CHUNK = 65_536  # vertices per block of the vertex-to-bone distance matrix


def run(mesh: Mesh, skel: Skeleton, *, options: PipelineOptions) -> SkinWeights:
    """Per-vertex weights on at most ``options.max_influences`` joints, rows summing to 1."""
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    n = len(verts)
    bones = skel.bones
    if len(bones) == 0:
        return _single_joint(n, skel.root)
    a = np.asarray(skel.positions, dtype=np.float64)[bones[:, 0]]
    b = np.asarray(skel.positions, dtype=np.float64)[bones[:, 1]]
    drivers, bone_driver = np.unique(bones[:, 0], return_inverse=True)
    dense = np.zeros((n, len(drivers)), dtype=np.float64)
    rig = np.asarray(mesh.rig_mask, dtype=bool)
    if rig.any():
        dense[rig] = _heat_weights(mesh, rig, a, b, bone_driver, len(drivers))
    if (~rig).any():
        dense[~rig] = _rigid_weights(mesh, ~rig, a, b, bone_driver, len(drivers))
    slot, weights = _prune(dense, options.max_influences)
    joints = np.where(weights > 0.0, drivers[slot], 0)
    return SkinWeights(joints=frozen_array(joints, np.int64), weights=frozen_array(weights, np.float64))


def _single_joint(n: int, root: int) -> SkinWeights:
    """Every vertex fully on ``root`` (a skeleton without bones)."""
    joints = np.zeros((n, SLOTS), dtype=np.int64)
    weights = np.zeros((n, SLOTS), dtype=np.float64)
    joints[:, 0], weights[:, 0] = root, 1.0
    return SkinWeights(joints=frozen_array(joints), weights=frozen_array(weights))


def segment_distances(points: F64, a: F64, b: F64) -> tuple[F64, F64]:
    """Distances (p, s) and closest points (p, s, 3) from points (p, 3) to segments a-b (s, 3)."""
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), np.finfo(np.float64).tiny)
    t = np.einsum("psk,sk->ps", points[:, None, :] - a[None], ab) / length2
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2), closest


def _nearest_bones(points: F64, a: F64, b: F64, k: int) -> tuple[I64, F64, F64]:
    """The k nearest bones of each point, sorted by distance: ids, distances, closest points."""
    p = len(points)
    ids = np.empty((p, k), dtype=np.int64)
    dist = np.empty((p, k), dtype=np.float64)
    near = np.empty((p, k, 3), dtype=np.float64)
    for lo in range(0, p, DISTANCE_CHUNK):
        hi = min(lo + DISTANCE_CHUNK, p)
        d, c = segment_distances(points[lo:hi], a, b)
        part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < d.shape[1] else np.tile(
            np.arange(d.shape[1]), (hi - lo, 1))
        order = np.argsort(np.take_along_axis(d, part, axis=1), axis=1, kind="stable")
        sel = np.take_along_axis(part, order, axis=1)
        ids[lo:hi] = sel
        dist[lo:hi] = np.take_along_axis(d, sel, axis=1)
        near[lo:hi] = np.take_along_axis(c, sel[..., None], axis=1)
    return ids, dist, near


def _visible(tm: trimesh.Trimesh, origins: F64, targets: F64, eps: float) -> BoolA:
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
    blocked = _occluded_embree(tm, start, direction, reach)
    if blocked is None:
        blocked = _occluded_trimesh(tm, start, direction, reach)
    out[idx[blocked]] = False
    return out


def _occluded_embree(tm: trimesh.Trimesh, start: F64, direction: F64, reach: F64
                     ) -> BoolA | None:
    """Any-hit occlusion queries with Embree (None when embreex is not installed)."""
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError:
        return None
    verts = np.asarray(tm.vertices, np.float64)
    corner = verts.min(axis=0)
    scale = 1.0 / max(float(np.ptp(verts, axis=0).max()), np.finfo(float).tiny)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene=scene, vertices=((verts - corner) * scale).astype(np.float32),
                 indices=np.asarray(tm.faces, np.int32))
    hit = scene.run(((start - corner) * scale).astype(np.float32), direction.astype(np.float32),
                    dists=(reach * scale).astype(np.float32), query="OCCLUDED")
    return np.asarray(hit) >= 0


def _occluded_trimesh(tm: trimesh.Trimesh, start: F64, direction: F64, reach: F64) -> BoolA:
    """First-hit queries through trimesh's ray interface (slow fallback)."""
    blocked = np.zeros(len(start), dtype=bool)
    locations, index_ray, _ = tm.ray.intersects_location(start, direction, multiple_hits=False)
    if len(index_ray):
        hit_t = np.einsum("rk,rk->r", locations - start[index_ray], direction[index_ray])
        blocked[index_ray[hit_t < reach[index_ray]]] = True
    return blocked


def _visibility(mesh: Mesh, verts: F64, near: F64, eps: float) -> BoolA:
    """(p, k) visibility of each candidate bone's closest point; all True if rays fail."""
    p, k = near.shape[:2]
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        return np.ones((p, k), dtype=bool)
    tm = trimesh.Trimesh(vertices=np.asarray(mesh.vertices), faces=faces, process=False)
    origins = np.repeat(verts, k, axis=0)
    try:
        vis = _visible(tm, origins, near.reshape(-1, 3), eps)
    except (ValueError, RuntimeError, MemoryError):
        return np.ones((p, k), dtype=bool)
    return vis.reshape(p, k)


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
    cot = np.zeros((len(faces), 3), dtype=np.float64)
    for c in range(3):
        e1 = tri[:, (c + 1) % 3] - tri[:, c]
        e2 = tri[:, (c + 2) % 3] - tri[:, c]
        cross = np.linalg.norm(np.cross(e1, e2), axis=1)
        dot = np.einsum("fk,fk->f", e1, e2)
        cot[:, c] = np.where(cross > 0.0, dot / np.where(cross > 0.0, cross, 1.0), 0.0)
    cot = np.clip(cot, 0.0, None)
    # the angle at corner c faces the edge joining corners c+1 and c+2
    i = np.concatenate([faces[:, (c + 1) % 3] for c in range(3)])
    j = np.concatenate([faces[:, (c + 2) % 3] for c in range(3)])
    w = 0.5 * cot.T.ravel()
    off = sp.coo_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                        shape=(n, n)).tocsr()
    stiffness = sp.diags(np.asarray(off.sum(axis=1)).ravel()) - off
    face_area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    area = np.bincount(faces.ravel(), weights=np.repeat(face_area / 3.0, 3), minlength=n).astype(
        np.float64)
    return stiffness.tocsr(), area


def _submesh_faces(faces: I64, keep: BoolA) -> tuple[I64, I64]:
    """Faces with every corner kept, renumbered into the kept vertices; and the kept ids."""
    kept = np.flatnonzero(keep)
    remap = np.full(len(keep), -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    sub = faces[keep[faces].all(axis=1)]
    return remap[sub], kept


def _heat_weights(
    mesh: Mesh, rig: BoolA, a: F64, b: F64, bone_driver: I64, n_drivers: int
) -> F64:
    """Dense (r, j) diffused weights of the rigged vertices."""
    faces, kept = _submesh_faces(np.asarray(mesh.faces, dtype=np.int64), rig)
    verts = np.asarray(mesh.vertices, dtype=np.float64)[kept]
    diag = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0))) or 1.0
    dmin = MIN_DISTANCE_REL * diag
    k = min(CANDIDATE_BONES, len(a))
    ids, dist, near = _nearest_bones(verts, a, b, k)
    visible = _visibility(mesh, verts, near, RAY_EPS_REL * diag)
    component = np.asarray(mesh.component, dtype=np.int64)[kept]
    visible = _blind_components_see_all(visible, component)
    heat, target = _heat_sources(dist, ids, visible, bone_driver, n_drivers, dmin)
    stiffness, area = cotangent_stiffness(verts, faces)
    area = np.maximum(area, AREA_FLOOR_REL * max(float(area.mean()), np.finfo(float).tiny))
    system = (stiffness + sp.diags(area * heat)).tocsc()
    solve = splu(system, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                 options={"SymmetricMode": True})
    rhs = (area * heat)[:, None] * target
    return np.asarray(solve.solve(rhs), dtype=np.float64)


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
