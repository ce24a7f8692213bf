"""Proxy stage: a mesh with more vertices than ``work_vertices`` is rigged on a simplified
copy, and the per-vertex results are mapped back to every vertex of the original.

The copy clusters the vertices on a grid (Rossignac and Borrel's vertex clustering), one
cell at a time within each connected body, so that bodies apart stay apart: a cell's
vertices become one, at their mean, and faces whose corners fall in fewer than three cells
go. The cell's edge is searched so that the proxy has at most ``work_vertices`` vertices.
Every stage from the projection to the ragdoll sees the proxy; the export writes the
original mesh, each vertex with the skin weights and driving joint of its cell. At the
default size a cell is a few millimetres on a human-sized figure, far below the lengths
over which heat weights change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from autoragdoll.pipeline import geometry
from autoragdoll.pipeline.results import F64, I64, Mesh, Skeleton, SkinWeights, frozen_array

STAGE = "proxy"
CELL_SEARCH_STEPS = 8  # at most this many cell sizes are tried (each one pass over the vertices)
TARGET_SLACK = 0.15  # a proxy with at least (1 - TARGET_SLACK) x work_vertices is taken
SHRINK = 0.97  # a cell size that gives too many vertices is grown past the estimate by 1/SHRINK
ORPHAN_CANDIDATES = 8  # nearest referenced cells searched for one of a faceless cell's body


@dataclass(frozen=True, slots=True)
class Proxy:
    """The working mesh of a large input and how its vertices map back.

    mesh : the simplified Mesh (same up, colour, source format and watertight flag; no uv)
    cell : (n,) int64, the proxy vertex each original vertex was merged into
    size : float, the grid cell's edge (input units)
    """

    mesh: Mesh
    cell: I64
    size: float


def needed(mesh: Mesh, work_vertices: int) -> bool:
    """Whether ``mesh`` is rigged on a proxy (more vertices than ``work_vertices``; 0: never)."""
    return 0 < work_vertices < len(mesh.vertices)


def build(mesh: Mesh, work_vertices: int) -> Proxy:
    """The clustered proxy of ``mesh`` with at most ``work_vertices`` vertices."""
    v = np.asarray(mesh.vertices, np.float64)
    comp = np.asarray(mesh.component, np.int64)
    lo, hi = geometry.bounds(v)
    size = _first_size(mesh, work_vertices, float((hi - lo).max()))
    cell, count = _cells(v, comp, lo, hi, size)
    for _ in range(CELL_SEARCH_STEPS - 1):
        if (1.0 - TARGET_SLACK) * work_vertices <= count <= work_vertices:
            break
        # occupied cells of a surface go as size^-2
        size *= math.sqrt(count / work_vertices) / (SHRINK if count > work_vertices else 1.0)
        cell, count = _cells(v, comp, lo, hi, size)
    while count > work_vertices:  # never more than asked for
        size /= SHRINK
        cell, count = _cells(v, comp, lo, hi, size)
    cell, count = _adopt_orphans(v, comp, np.asarray(mesh.faces, np.int64).reshape(-1, 3),
                                 cell, count)
    return Proxy(_clustered(mesh, cell, count), cell, size)


def transfer(proxy: Proxy, skel: Skeleton, skin: SkinWeights) -> tuple[Skeleton, SkinWeights]:
    """The skeleton and skin weights of the proxy's rig, per original vertex (its cell's)."""
    cell = proxy.cell
    return (replace(skel, vertex_joint=frozen_array(np.asarray(skel.vertex_joint)[cell])),
            SkinWeights(joints=frozen_array(np.asarray(skin.joints)[cell]),
                        weights=frozen_array(np.asarray(skin.weights)[cell])))


def diagnostics(proxy: Proxy, original: Mesh) -> dict[str, float | int]:
    """Sizes of the proxy, for diagnostics.json."""
    return {"vertices": int(len(proxy.mesh.vertices)), "faces": int(len(proxy.mesh.faces)),
            "original_vertices": int(len(original.vertices)), "cell": float(proxy.size)}


def _first_size(mesh: Mesh, target: int, span: float) -> float:
    """A first cell edge: one vertex per size^2 of surface area."""
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    area = 0.5 * float(geometry.row_norms(geometry.cross_rows(v[f[:, 1]] - v[f[:, 0]],
                                                              v[f[:, 2]] - v[f[:, 0]])).sum())
    size = math.sqrt(area / max(target, 1)) if area > 0.0 else 0.0
    return size if size > 0.0 else max(span, 1e-12) / max(target, 1) ** (1.0 / 3.0)


def _cells(v: F64, comp: I64, lo: F64, hi: F64, size: float) -> tuple[I64, int]:
    """(n,) cell index of each vertex (cells of one body only) and the number of cells."""
    dims = np.floor((hi - lo) / size).astype(np.int64) + 1
    ijk = np.minimum(np.floor((v - lo) / size).astype(np.int64), dims - 1)
    key = ((comp * dims[0] + ijk[:, 0]) * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, cell = np.unique(key, return_inverse=True)
    cell = np.asarray(cell, np.int64).ravel()
    return cell, int(cell.max()) + 1 if len(cell) else 0


def _adopt_orphans(v: F64, comp: I64, faces: I64, cell: I64, count: int) -> tuple[I64, int]:
    """Cells that no surviving face references (all their faces collapsed) joined to the
    nearest referenced cell of the same body, or of any body when the whole body collapsed;
    (n,) renumbered cells and their count. A vertex with no face would have no neighbours
    to take its weights from, and would make the heat system singular."""
    corners = cell[faces]
    alive = ((corners[:, 0] != corners[:, 1]) & (corners[:, 1] != corners[:, 2])
             & (corners[:, 0] != corners[:, 2]))
    referenced = np.zeros(count, bool)
    referenced[corners[alive].ravel()] = True
    if referenced.all() or not referenced.any():
        return cell, count
    members = np.bincount(cell, minlength=count).astype(np.float64)
    centre = np.stack([np.bincount(cell, weights=v[:, k], minlength=count) for k in range(3)],
                      axis=1) / np.maximum(members, 1.0)[:, None]
    body = np.zeros(count, np.int64)
    body[cell] = comp
    keep = np.flatnonzero(referenced)
    orphan = np.flatnonzero(~referenced)
    k = min(ORPHAN_CANDIDATES, len(keep))
    _, near = cKDTree(centre[keep]).query(centre[orphan], k=k)
    near = keep[np.asarray(near, np.int64).reshape(len(orphan), k)]
    same = body[near] == body[orphan][:, None]
    pick = np.where(same.any(axis=1), near[np.arange(len(orphan)), np.argmax(same, axis=1)],
                    near[:, 0])
    target = np.arange(count)
    target[orphan] = pick
    _, renumbered = np.unique(target[cell], return_inverse=True)
    return np.asarray(renumbered, np.int64).ravel(), len(keep)


def _clustered(mesh: Mesh, cell: I64, count: int) -> Mesh:
    """The mesh with each cell's vertices merged at their mean."""
    v = np.asarray(mesh.vertices, np.float64)
    members = np.bincount(cell, minlength=count).astype(np.float64)
    verts = np.stack([np.bincount(cell, weights=v[:, k], minlength=count) for k in range(3)],
                     axis=1) / members[:, None]
    n = np.asarray(mesh.normals, np.float64)
    normals = np.stack([np.bincount(cell, weights=n[:, k], minlength=count) for k in range(3)],
                       axis=1).astype(np.float64)
    length = geometry.row_norms(normals)
    normals = np.where(length[:, None] > 0.0, normals / np.maximum(length, 1e-300)[:, None],
                       np.asarray(mesh.up, np.float64)[None])
    faces = cell[np.asarray(mesh.faces, np.int64).reshape(-1, 3)]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                  & (faces[:, 0] != faces[:, 2])]
    s = np.sort(faces, axis=1)
    _, first = np.unique((s[:, 0] * count + s[:, 1]) * count + s[:, 2], return_index=True)
    faces = faces[np.sort(first)]  # one face per corner triple, in the input's order
    rigged = np.bincount(cell, weights=np.asarray(mesh.rig_mask, np.float64), minlength=count)
    comp = np.zeros(count, np.int64)
    comp[cell] = np.asarray(mesh.component, np.int64)  # one body per cell
    return Mesh(
        vertices=frozen_array(verts), faces=frozen_array(faces), normals=frozen_array(normals),
        uv=None, color=mesh.color, component=frozen_array(comp),
        rig_mask=frozen_array(rigged > 0.0), up=mesh.up, source_format=mesh.source_format,
        watertight=mesh.watertight,
    )
