"""Geometry shared by the stages: segment distances, the rigged submesh, surface sampling,
tolerances, and the one ray index that every ray-casting stage uses.

Tolerance policy (one for the whole pipeline):

* divisions guard their denominator with :data:`TINY` (so a zero-length bone measures to
  its first end and a zero vector stays zero);
* geometric tolerances are relative: a length below ``REL_EPS * size`` (``size`` the
  model's bounding-box diagonal, :func:`model_size`) is zero, ray offsets are
  ``RAY_EPS_REL * size``.

Ray casting goes through :class:`RigSurface`, built once per run from the rigged faces: it
holds one BVH (Embree through ``embreex`` when importable, else :class:`GridRays`, a
chunked numpy uniform grid with bounded memory) shared by refinement, skeleton containment
and skinning visibility.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from autoragdoll.pipeline.results import F64, I64, BoolA, Mesh

log = logging.getLogger(__name__)

TINY = float(np.finfo(np.float64).tiny)  # floor of every denominator
REL_EPS = 1e-9  # lengths below this share of the model size are zero
RAY_EPS_REL = 1e-4  # ray start offset and end slack, share of the model size
DISTANCE_CHUNK = 2_048  # points per block of a point-to-segment distance matrix (fits in cache)
FACE_CHUNK = 16_384  # faces per block of per-face arithmetic (its temporaries stay in cache)


# ----------------------------------------------------------------------------- measures


def model_size(vertices: F64) -> float:
    """Bounding-box diagonal of ``vertices`` (n, 3); 1.0 for an empty or single point."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    if len(v) == 0:
        return 1.0
    return float(np.linalg.norm(extent(v))) or 1.0


# numpy reduces a (n, 3) array over its long axis, or over its 3-wide one, far slower than
# it reduces a column: these give the same numbers (min and max are exact; a 3-term sum
# runs left to right either way) at a fraction of the cost on big arrays.


def bounds(v: F64) -> tuple[F64, F64]:
    """(v.min(axis=0), v.max(axis=0)) of a non-empty (n, k) array, one column at a time."""
    cols = range(v.shape[1])
    return (np.array([v[:, k].min() for k in cols], v.dtype),
            np.array([v[:, k].max() for k in cols], v.dtype))


def extent(v: F64) -> F64:
    """np.ptp(v, axis=0) of a non-empty (n, k) array, one column at a time."""
    lo, hi = bounds(v)
    out: F64 = hi - lo
    return out


def column_means(v: F64) -> F64:
    """v.mean(axis=0) of a non-empty (n, k) array: numpy sums over the long axis row after
    row, which is what a column's cumulative sum does (not the pairwise sum of a column)."""
    if len(v) == 0:
        return np.asarray(v.mean(axis=0), np.float64)  # numpy's NaN and warning
    sums = np.array([np.cumsum(v[:, k])[-1] for k in range(v.shape[1])], np.float64)
    out: F64 = sums / len(v)
    return out


def row_norms(v: F64) -> F64:
    """np.linalg.norm(v, axis=1) of (n, 3) v: the same sums in the same order."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.asarray(np.sqrt(x * x + y * y + z * z), np.float64)


NARROW_ROWS = 8  # numpy sums a row shorter than this left to right (pairwise from 8 on)


def row_sums(v: NDArray[Any]) -> NDArray[Any]:
    """v.sum(axis=1) of a (n, k) array: the same numbers (a row of fewer than NARROW_ROWS
    summed left to right, as numpy does), one column at a time; numpy's own for wider rows."""
    if v.ndim != 2 or not 0 < v.shape[1] < NARROW_ROWS or v.dtype == np.bool_:
        return np.asarray(v.sum(axis=1))
    out = v[:, 0].copy()
    for k in range(1, v.shape[1]):
        out += v[:, k]
    return out


def row_mins(v: F64) -> F64:
    """v.min(axis=1) of a (n, k) float array with k >= 1, one column at a time (a minimum
    is exact in any order)."""
    out = v[:, 0].copy()
    for k in range(1, v.shape[1]):
        np.minimum(out, v[:, k], out=out)
    return out


def rows_all(b: BoolA) -> BoolA:
    """b.all(axis=1) of a (n, 3) boolean array."""
    return np.asarray(b[:, 0] & b[:, 1] & b[:, 2], np.bool_)


def all_marked(mask: BoolA, faces: I64) -> BoolA:
    """(m,) mask[faces].all(axis=1): faces whose three corners are all marked."""
    return np.asarray(mask[faces[:, 0]] & mask[faces[:, 1]] & mask[faces[:, 2]], np.bool_)


def segment_params(points: F64, a: F64, b: F64) -> tuple[F64, F64]:
    """Distances (p, s) from points (p, 3) to segments a-b (s, 3), and the parameter in
    [0, 1] of each closest point along its segment (p, s); the distance one coordinate at
    a time (the same sums as ``np.linalg.norm``), without (p, s, 3) closest points."""
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), TINY)
    # the projection (points - a) . ab, one (p, s) plane per coordinate, summed as numpy's
    # einsum("psk,sk->ps") sums its three products (the first and last, then the middle)
    rel = [points[:, k, None] - a[None, :, k] for k in range(3)]
    for k in range(3):
        rel[k] *= ab[None, :, k]
    t = rel[0]
    t += rel[2]
    t += rel[1]
    t /= length2
    np.clip(t, 0.0, 1.0, out=t)
    acc = np.empty_like(t)
    dk = np.empty_like(t)
    for k in range(3):
        np.multiply(t, ab[None, :, k], out=dk)
        dk += a[None, :, k]
        np.subtract(points[:, k, None], dk, out=dk)
        dk *= dk
        if k == 0:
            acc[...] = dk
        else:
            acc += dk
    return np.sqrt(acc, out=acc), t


def segment_distances(points: F64, a: F64, b: F64) -> tuple[F64, F64]:
    """Distances (p, s) and closest points (p, s, 3) from points (p, 3) to segments a-b (s, 3)."""
    d, t = segment_params(points, a, b)
    return d, a[None] + t[..., None] * (b - a)[None]


def paired_segment_distance(points: F64, a: F64, b: F64) -> F64:
    """(p, w) distances from each point (p, 3) to its own w segments a-b (p, w, 3).

    One coordinate at a time (the same sums, in the same order, as over the last axis)."""
    p = [points[:, None, k] for k in range(3)]
    ak = [a[..., k] for k in range(3)]
    ab = [b[..., k] - ak[k] for k in range(3)]
    num = (p[0] - ak[0]) * ab[0] + (p[1] - ak[1]) * ab[1] + (p[2] - ak[2]) * ab[2]
    den = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]
    t = np.clip(num / np.maximum(den, TINY), 0.0, 1.0)
    acc = np.zeros_like(t)
    for k in range(3):
        dk = p[k] - (ak[k] + t * ab[k])
        acc += dk * dk
    out: F64 = np.sqrt(acc)
    return out


def segment_distance(points: F64, a: F64, b: F64) -> F64:
    """(p, s) distances from points (p, 3) to segments a-b (s, 3), in blocks of points."""
    out = np.empty((len(points), len(a)), np.float64)
    for lo in range(0, len(points), DISTANCE_CHUNK):
        out[lo:lo + DISTANCE_CHUNK] = segment_params(points[lo:lo + DISTANCE_CHUNK], a, b)[0]
    return out


FLAT_SHARE = 1e-3  # a body thinner than this share of its length is flat


def thickness_share(points: F64) -> float:
    """Extent along the least principal axis over the extent along the largest (0 when flat)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 3:
        return 0.0
    x = p - column_means(p)
    _, vecs = np.linalg.eigh(x.T @ x)
    ext = extent(x @ vecs)
    return float(ext[0] / ext[2]) if ext[2] > 0.0 else 0.0


# ----------------------------------------------------------------------------- submesh


def rigged_faces(mesh: Mesh) -> I64:
    """(m, 3) int64 faces whose three vertices are all rigged, in the mesh's numbering
    (the mesh's own faces when every vertex is rigged)."""
    f = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    rig = np.asarray(mesh.rig_mask, bool)
    if rig.all():  # every face (no copy)
        return f
    keep = all_marked(rig, f) if len(f) else np.zeros(0, bool)
    return np.asarray(f[keep], np.int64)


def submesh(faces: I64, keep: BoolA) -> tuple[I64, I64]:
    """Faces with every corner kept, renumbered into the kept vertices; and the kept ids."""
    kept = np.flatnonzero(keep)
    if len(kept) == len(keep):  # every vertex: the faces as they are
        return faces, kept
    remap = np.full(len(keep), -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    sub = faces[all_marked(keep, faces)]
    return remap[sub], kept


def is_watertight(n: int, faces: I64) -> bool:
    """Every undirected edge of ``faces`` (over ``n`` vertices) is shared by exactly two faces."""
    if len(faces) == 0:
        return False
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    keys = np.sort(np.minimum(a, b) * np.int64(n) + np.maximum(a, b))
    if len(keys) % 2:
        return False
    first, second = keys[0::2], keys[1::2]
    return bool(np.all(first == second) and np.all(second[:-1] != first[1:]))


def inside_spans(t: F64, entering: BoolA) -> F64:
    """(2m,) start and end depths of the spans a ray spends inside the body, from its sorted
    crossings (t) and whether each enters a surface: nested or overlapping shells (a joint
    inside a robot's arm plate, a body inside its clothes) make one span. Crossings whose
    sides do not nest (open or flipped shells) pair up in order instead."""
    depth = np.cumsum(np.where(entering, 1, -1))
    if len(t) == 0 or depth.min() < 0 or depth[-1] != 0:
        return t
    opens = np.flatnonzero(entering & (depth == 1))
    closes = np.flatnonzero(~entering & (depth == 0))
    return np.asarray(np.stack([t[opens], t[closes]], axis=1).reshape(-1), np.float64)


def corners(vertices: F64, faces: I64) -> list[list[F64]]:
    """The faces' corners one coordinate at a time: ``corner[c][k]`` (m,) is
    ``vertices[faces][:, c, k]``, contiguous (no (m, 3, 3) triangles)."""
    cols = [np.ascontiguousarray(vertices[:, k], dtype=np.float64) for k in range(3)]
    return [[col[faces[:, c]] for col in cols] for c in range(3)]


def triangle_areas(tri: F64) -> F64:
    """Areas (m,) of triangles (m, 3, 3)."""
    return corner_areas([[tri[:, c, k] for k in range(3)] for c in range(3)])


def _face_blocks(per_face: Callable[[list[list[F64]]], F64], corner: list[list[F64]]) -> F64:
    """``per_face(corner)`` (m,), computed FACE_CHUNK faces at a time (elementwise: the same
    numbers, with temporaries that stay in cache)."""
    m = len(corner[0][0])
    if m <= FACE_CHUNK:
        return per_face(corner)
    first = per_face([[x[:FACE_CHUNK] for x in c] for c in corner])
    out = np.empty(m, first.dtype)
    out[:FACE_CHUNK] = first
    for lo in range(FACE_CHUNK, m, FACE_CHUNK):
        out[lo:lo + FACE_CHUNK] = per_face([[x[lo:lo + FACE_CHUNK] for x in c] for c in corner])
    return out


def corner_areas(corner: list[list[F64]]) -> F64:
    """Areas (m,) of the triangles of :func:`corners` (the numbers of :func:`triangle_areas`)."""
    return _face_blocks(_corner_areas, corner)


def _corner_areas(corner: list[list[F64]]) -> F64:
    a = [corner[1][k] - corner[0][k] for k in range(3)]  # edge vectors, one coordinate at a time
    b = [corner[2][k] - corner[0][k] for k in range(3)]
    cx = a[1] * b[2] - a[2] * b[1]
    cy = a[2] * b[0] - a[0] * b[2]
    cz = a[0] * b[1] - a[1] * b[0]
    cx *= cx
    cy *= cy
    cz *= cz
    cx += cy
    cx += cz
    out: F64 = np.sqrt(cx, out=cx)
    out *= 0.5
    return out


def triple_products(corner: list[list[F64]]) -> F64:
    """(m,) c0 . (c1 x c2) of each face's corners (:func:`corners`): the cross product's
    differences as ``cross_rows`` makes them, the three products summed as numpy's
    ``einsum("fk,fk->f")`` sums them (the first and last, then the middle)."""
    return _face_blocks(_triple_products, corner)


def _triple_products(corner: list[list[F64]]) -> F64:
    a, b, c = corner
    x = b[1] * c[2] - b[2] * c[1]
    y = b[2] * c[0] - b[0] * c[2]
    z = b[0] * c[1] - b[1] * c[0]
    x *= a[0]
    z *= a[2]
    y *= a[1]
    x += z
    x += y
    return x


def sample_triangles(tri: F64, areas: F64, count: int, rng: np.random.Generator
                     ) -> tuple[F64, I64]:
    """``count`` area-uniform random points on triangles (m, 3, 3) and each one's triangle.

    Deterministic for a seeded ``rng``: one draw picks the triangles, one the barycentrics.
    """
    return _sample(lambda idx, c, k: tri[idx, c, k], len(tri), areas, count, rng)


def sample_corners(corner: list[list[F64]], areas: F64, count: int, rng: np.random.Generator
                   ) -> tuple[F64, I64]:
    """:func:`sample_triangles` of the triangles of :func:`corners` (the same points),
    gathering only the sampled faces' corners."""
    return _sample(lambda idx, c, k: corner[c][k][idx], len(corner[0][0]), areas, count, rng)


def _sample(coordinate: Any, m: int, areas: F64, count: int, rng: np.random.Generator
            ) -> tuple[F64, I64]:
    """The draws of :func:`sample_triangles` over m triangles; ``coordinate(idx, c, k)``
    gives coordinate k of corner c of the drawn ones. Each coordinate is computed on its own
    contiguous arrays, with the products and sums a (count, 3, 3) corner array would take."""
    cdf = np.cumsum(areas)
    idx = np.minimum(_search_right(cdf, rng.random(count) * cdf[-1]), m - 1)
    r1, r2 = rng.random((2, count))
    flip = r1 + r2 > 1.0
    r1, r2 = np.where(flip, 1.0 - r1, r1), np.where(flip, 1.0 - r2, r2)
    out: F64 = np.empty((count, 3))
    for k in range(3):
        a, b, c = (coordinate(idx, j, k) for j in range(3))
        out[:, k] = a + r1 * (b - a) + r2 * (c - a)
    return out, np.asarray(idx, np.int64)


def _search_right(sorted_values: F64, keys: F64) -> I64:
    """np.searchsorted(sorted_values, keys, side="right"), the keys looked up in ascending
    order (each answer is the same; sorted keys walk the array in order). Any order that
    sorts the keys gives the same answers (equal keys have one), so numpy's default (SIMD)
    sort serves, several times faster than a stable one."""
    order = np.argsort(keys)
    out = np.empty(len(keys), np.int64)
    out[order] = np.searchsorted(sorted_values, keys[order], side="right")
    return out


def sample_surface(vertices: F64, faces: I64, count: int, rng: np.random.Generator
                   ) -> tuple[F64, I64]:
    """(count, 3) area-uniform random points on ``faces`` of ``vertices`` and their face ids."""
    corner = corners(np.asarray(vertices, np.float64), faces)
    return sample_corners(corner, corner_areas(corner), count, rng)


def closest_point(tm: trimesh.Trimesh, points: F64) -> tuple[F64, F64, I64]:
    """Closest surface point of each point (p, 3): points (p, 3), distances (p,), face ids (p,).

    The nearest vertex bounds the distance; faces whose box meets that cube are the
    candidates (as in ``trimesh.proximity.closest_point``, without building its R-tree over
    every face: the few points asked about are tested against the faces' boxes one axis at
    a time). Of the faces equally near (the point is nearest an edge or a vertex) the one
    whose normal points most at the point wins, whatever order the faces come in.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    faces = np.asarray(tm.faces, np.int64).reshape(-1, 3)
    verts = np.asarray(tm.vertices, np.float64)
    if len(pts) == 0 or len(faces) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64)
    corner = [np.ascontiguousarray(verts[faces[:, c]].T) for c in range(3)]  # (3, m) each
    lo = np.minimum(np.minimum(corner[0], corner[1]), corner[2])
    hi = np.maximum(np.maximum(corner[0], corner[1]), corner[2])
    mask = np.zeros(len(verts), bool)
    mask[faces] = True
    used = verts[mask]
    tol = trimesh.tol.merge
    cand_pt, cand_face = [], []
    for i, q in enumerate(pts):
        d = float(np.sqrt(np.min(((used - q) ** 2).sum(axis=1)))) + tol
        f = np.flatnonzero((lo[0] <= q[0] + d) & (hi[0] >= q[0] - d))
        for k in (1, 2):
            f = f[(lo[k, f] <= q[k] + d) & (hi[k, f] >= q[k] - d)]
        cand_pt.append(np.full(len(f), i, np.int64))
        cand_face.append(f)
    pi, fi = np.concatenate(cand_pt), np.concatenate(cand_face)
    close = trimesh.triangles.closest_point(verts[faces[fi]], pts[pi])
    vec = pts[pi] - close
    dist2 = np.einsum("ij,ij->i", vec, vec)
    best2 = np.full(len(pts), np.inf)
    np.minimum.at(best2, pi, dist2)
    # of the faces equally near (a closest point on an edge or a vertex), the one whose
    # normal points most at the point wins; then the lower face id
    tied = (dist2 - best2[pi] < tol) & (best2[pi] > tol)
    normal = np.asarray(tm.face_normals, np.float64)[fi]  # cached: callers use it too
    facing = np.where(tied, np.einsum("ij,ij->i", normal, vec), -np.inf)
    order = np.lexsort((fi, -facing, dist2 - best2[pi] >= tol, pi))
    first = order[np.searchsorted(pi[order], np.arange(len(pts)))]
    return (np.asarray(close[first], np.float64), np.sqrt(dist2[first]),
            np.asarray(fi[first], np.int64))


# ----------------------------------------------------------------------------- rays


@functools.cache
def embree_available() -> bool:
    """True when Embree (``embreex``) can be imported; warns once when it cannot."""
    try:
        from embreex import rtcore_scene  # noqa: F401
    except ImportError:
        log.warning("embreex is not installed: ray queries use the slower numpy grid backend "
                    "(GridRays); install embreex for the fast Embree backend")
        return False
    return True


@dataclass(frozen=True, slots=True)
class RigSurface:
    """The rigged faces of a mesh and the one ray index built over them.

    mesh : trimesh.Trimesh over all mesh vertices (unreferenced ones included) and the
        rigged faces; its ``ray`` is the shared index (Embree, or :class:`GridRays`)
    size : model size (bounding-box diagonal of every vertex)
    backend : "embree" or "grid"
    """

    mesh: trimesh.Trimesh
    size: float
    backend: str

    @staticmethod
    def build(mesh: Mesh) -> RigSurface:
        """The rigged surface of ``mesh`` with its ray index (built lazily, then kept)."""
        return RigSurface.over(mesh, rigged_faces(mesh))

    @property
    def every_face(self) -> int:
        """Number of faces indexed."""
        return len(self.mesh.faces)

    @staticmethod
    def over(mesh: Mesh, faces: I64) -> RigSurface:
        """A ray index over the given faces of ``mesh`` (any subset of its faces)."""
        tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), faces, process=False)
        backend = "embree" if embree_available() else "grid"
        # trimesh's intersector interface
        tm.ray = EmbreeRays(tm) if backend == "embree" else GridRays(tm)  # type: ignore[assignment]
        return RigSurface(mesh=tm, size=model_size(mesh.vertices), backend=backend)

    @property
    def empty(self) -> bool:
        return len(self.mesh.faces) == 0

    def all_hits(self, origins: F64, directions: F64) -> tuple[I64, F64]:
        """Every surface crossing of the rays: (ray index (h,), hit point (h, 3))."""
        if self.empty or len(origins) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3), np.float64)
        loc, ray, _ = self.mesh.ray.intersects_location(origins, directions, multiple_hits=True)
        return np.asarray(ray, np.int64), np.asarray(loc, np.float64).reshape(-1, 3)

    def all_crossings(self, origins: F64, directions: F64) -> tuple[I64, F64, BoolA]:
        """Like :meth:`all_hits`, plus whether each crossing enters the face's front side
        (the ray runs against its normal: into the body, on an outward-facing surface)."""
        if self.empty or len(origins) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3), np.float64), np.zeros(0, bool)
        loc, ray, tri = self.mesh.ray.intersects_location(origins, directions,
                                                         multiple_hits=True)
        ray = np.asarray(ray, np.int64)
        normals = self._face_normals(np.asarray(tri, np.int64))
        entering = np.einsum("ij,ij->i", normals, np.asarray(directions, np.float64)[ray]) < 0.0
        return ray, np.asarray(loc, np.float64).reshape(-1, 3), entering

    def _face_normals(self, which: I64) -> F64:
        """Unit normals of faces ``which`` (trimesh's face_normals)."""
        ray = self.mesh.ray
        if isinstance(ray, EmbreeRays):
            return ray.face_normals(which)
        return np.asarray(self.mesh.face_normals, np.float64)[which]

    def first_hits(self, origins: F64, directions: F64) -> tuple[I64, F64]:
        """The first crossing of each ray that hits: (ray index (h,), hit point (h, 3))."""
        if self.empty or len(origins) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3), np.float64)
        loc, ray, _ = self.mesh.ray.intersects_location(origins, directions, multiple_hits=False)
        return np.asarray(ray, np.int64), np.asarray(loc, np.float64).reshape(-1, 3)

    def occluded(self, start: F64, direction: F64, reach: F64) -> BoolA:
        """(r,) True where the segment start + [0, reach] * direction (unit) crosses the surface."""
        if self.empty or len(start) == 0:
            return np.zeros(len(start), bool)
        ray: EmbreeRays | GridRays = self.mesh.ray  # type: ignore[assignment]
        return ray.occluded(start, direction, reach)

    def contains(self, points: F64) -> BoolA:
        """(p,) True for points inside the rigged surface, by ray parity.

        Each point casts a ray both ways along CONTAINS_DIRECTIONS in turn, until the two
        parities agree or one way meets nothing (free space); a point no direction settles
        takes the majority of its forward parities. Fixed directions make the answer the
        same on every run, also on open meshes (trimesh's ``contains_points`` retries such
        points along a random direction).
        """
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.zeros(len(pts), bool)
        if self.empty or len(pts) == 0:
            return out
        index = self.mesh.ray
        lo, hi = index.bounds() if isinstance(index, EmbreeRays) else self.mesh.bounds
        pending = np.flatnonzero(((pts >= lo) & (pts <= hi)).all(axis=1))
        votes = np.zeros(len(pts), np.int64)
        for d in CONTAINS_DIRECTIONS:
            if len(pending) == 0:
                break
            n = len(pending)
            dirs = np.broadcast_to(d, (n, 3))
            ray, _ = self.all_hits(np.vstack([pts[pending], pts[pending]]), np.vstack([dirs, -dirs]))
            hits = np.bincount(ray, minlength=2 * n).reshape(2, n)
            odd = hits % 2 == 1
            settled = (odd[0] == odd[1]) | (hits == 0).any(axis=0)
            out[pending[settled]] = odd[0][settled] & (hits[:, settled] > 0).all(axis=0)
            votes[pending] += np.where(odd[0], 1, -1)
            pending = pending[~settled]
        out[pending] = votes[pending] > 0
        return out


RAY_OFFSET_FACTOR = 1e-6  # trimesh's Embree step past a hit face, share of the mesh scale
RAY_OFFSET_FLOOR = 1e-8  # ...and its least step
RAY_MAX_HITS = 100  # trimesh's most hits along one ray


class EmbreeRays:
    """trimesh's Embree ray queries (``ray_pyembree.RayMeshIntersector``), the same answers
    by the same arithmetic: the same scaled float32 scene, first hits, multiple-hit stepping
    and hit points; built from the faces' corners without trimesh's (m, 3, 3) triangles or
    its cache checks (a hash of the mesh arrays on every query), and with an any-hit
    :meth:`occluded` query on the same scene. The face normals it makes are handed to the
    mesh (trimesh's own values), as trimesh's intersector leaves them cached there."""

    def __init__(self, tm: trimesh.Trimesh) -> None:
        self.mesh = tm
        self._scene: Any = None
        self._origin = np.zeros(3)
        self._scale = 1.0
        self._size = 1.0
        self._bounds: tuple[F64, F64] | None = None
        self._columns: list[F64] | None = None

    def _built(self) -> Any:
        """The Embree scene, built on the first query."""
        if self._scene is None:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            verts = np.asarray(self.mesh.vertices, np.float64)
            faces = np.asarray(self.mesh.faces, np.int64)
            self._size = _trimesh_scale(self.bounds())
            self._scale = 100.0 / self._size
            self._origin = bounds(verts)[0]
            scaled = verts - self._origin
            scaled *= self._scale
            scene = rtcore_scene.EmbreeScene()
            # float64 coordinates: the scene stores each as float32, as astype rounds it; the
            # indices as they are (each is copied to an unsigned int one by one either way)
            TriangleMesh(scene=scene, vertices=scaled, indices=faces)
            self._scene = scene
        return self._scene

    def _run(self, origins: F64, directions: F64, **kwargs: Any) -> Any:
        """The scene's query on rays in the mesh's frame (trimesh's scaling)."""
        scene = self._built()
        scaled = (np.array(origins, dtype=np.float64) - self._origin) * self._scale
        return scene.run(scaled.astype(np.float32), directions.astype(np.float32), **kwargs)

    def bounds(self) -> tuple[F64, F64]:
        """trimesh's ``bounds`` of the mesh: (lo, hi) corners of its referenced vertices' box."""
        if self._bounds is None:
            verts = np.asarray(self.mesh.vertices, np.float64)
            referenced = np.zeros(len(verts), dtype=bool)
            referenced[np.asarray(self.mesh.faces, np.int64)] = True
            self._bounds = bounds(verts[referenced]) if referenced.any() else (
                np.zeros(3), np.zeros(3))
        return self._bounds

    def face_normals(self, which: I64 | None = None) -> F64:
        """trimesh's face_normals (all faces, or rows ``which``): unit cross products
        (v1 - v0) x (v2 - v1), 0 when degenerate; made here for just the faces asked about
        (each row is unitised on its own: the same numbers for any set of rows), so that no
        trimesh cache check hashes the mesh."""
        verts = np.asarray(self.mesh.vertices, np.float64)
        faces = np.asarray(self.mesh.faces, np.int64)
        if which is not None:
            faces = faces[which]
        if self._columns is None:
            self._columns = [np.ascontiguousarray(verts[:, k]) for k in range(3)]
        corner = [[col[faces[:, c]] for col in self._columns] for c in range(3)]
        a = [corner[1][k] - corner[0][k] for k in range(3)]
        b = [corner[2][k] - corner[1][k] for k in range(3)]
        cross = np.empty((len(faces), 3))
        cross[:, 0] = a[1] * b[2] - a[2] * b[1]
        cross[:, 1] = a[2] * b[0] - a[0] * b[2]
        cross[:, 2] = a[0] * b[1] - a[1] * b[0]
        unit, valid = trimesh.util.unitize(cross, check_valid=True)
        if valid.all():
            return np.asarray(unit, np.float64)
        out = np.zeros((len(faces), 3))
        out[valid] = unit
        return out

    def intersects_location(self, ray_origins: Any, ray_directions: Any,
                            multiple_hits: bool = True, **_: Any) -> tuple[F64, I64, I64]:
        """trimesh's interface: (hit points (h, 3), ray index (h,), triangle index (h,))."""
        origins = np.array(ray_origins, dtype=np.float64)
        directions = trimesh.util.unitize(np.array(ray_directions, dtype=np.float64))
        self._built()
        base = max(RAY_OFFSET_FLOOR, self._size * RAY_OFFSET_FACTOR)
        offsets = directions * base
        verts = np.asarray(self.mesh.vertices, np.float64)
        first = np.asarray(self.mesh.faces, np.int64)[:, 0]
        tris, rays, points = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros((0, 3))]
        last = np.full(len(origins), -1, dtype=np.int64)
        live = np.arange(len(origins))
        for _depth in range(RAY_MAX_HITS):
            query = self._run(origins[live], directions[live])
            hit = query != -1
            if not hit.any():
                break
            hit_rays, hit_tris = live[hit], query[hit]
            dupe = last[hit_rays] == hit_tris  # stuck on the face it hit last
            last[hit_rays] = hit_tris
            ok_rays, ok_tris, dupe_rays = hit_rays[~dupe], hit_tris[~dupe], hit_rays[dupe]
            landed, valid = trimesh.intersections.planes_lines(
                plane_origins=verts[first[ok_tris]], plane_normals=self.face_normals(ok_tris),
                line_origins=origins[ok_rays], line_directions=directions[ok_rays])
            ok_rays, ok_tris = ok_rays[valid], ok_tris[valid]
            points.append(landed)
            tris.append(ok_tris)
            rays.append(ok_rays)
            if not multiple_hits:
                break
            origins[ok_rays] = landed + offsets[ok_rays]
            offsets[ok_rays] = directions[ok_rays] * base
            offsets[dupe_rays] *= 2.0
            origins[dupe_rays] += offsets[dupe_rays]
            live = np.concatenate([ok_rays, dupe_rays])
        return (np.concatenate(points), np.asarray(np.concatenate(rays), np.int64),
                np.asarray(np.concatenate(tris), np.int64))

    def occluded(self, start: F64, direction: F64, reach: F64) -> BoolA:
        """(r,) True where a unit ray meets a face within ``reach`` (any-hit query)."""
        self._built()
        hit = self._run(start, direction, dists=np.asarray(reach * self._scale, np.float32),
                        query="OCCLUDED")
        return np.asarray(hit) >= 0


def _trimesh_scale(box: tuple[F64, F64]) -> float:
    """trimesh's ``scale`` of a mesh of the given bounds: their diagonal (1.0 when that is
    below trimesh's zero)."""
    lo, hi = box
    scale = float(((hi - lo) ** 2).sum() ** 0.5)
    return scale if scale >= trimesh.tol.zero else 1.0


# ray directions of the parity test, tried in turn (the first is trimesh's default)
CONTAINS_DIRECTIONS = tuple(np.asarray(d) / np.linalg.norm(d) for d in (
    (0.4395064455, 0.617598629942, 0.652231566745), (-0.7215, 0.2817, 0.6325),
    (0.1513, -0.8764, 0.4572)))
GRID_TRIANGLES_PER_CELL = 1.0  # target mean triangles per occupied grid cell
GRID_MAX_CELLS = 256  # cells along the longest axis at most
GRID_STEP_BUDGET = 16_384  # ray steps (of one cell) traversed per batch: bounds memory
GRID_PAIR_BUDGET = 1 << 18  # (ray, triangle) pairs tested per batch
GRID_BIN_BUDGET_PER_FACE = 16  # grid entries per triangle at most (slanted slivers)
GRID_BIN_SLACK = 1 << 20


class GridRays:
    """Exact ray-triangle queries through a uniform grid, in bounded batches (no Embree).

    The grid's cell is sized to hold about GRID_TRIANGLES_PER_CELL triangles; a ray visits
    the cells its path overlaps, one cell-long step at a time, and is tested (Moller-
    Trumbore, edges inclusive) against the triangles listed there. Memory per batch is
    bounded by GRID_STEP_BUDGET and GRID_PAIR_BUDGET, whatever the mesh.
    Implements the part of trimesh's intersector interface that the pipeline uses.
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        self._tri = v[f] if len(f) else np.zeros((0, 3, 3))
        self._v0 = np.ascontiguousarray(self._tri[:, 0])
        self._e1 = np.ascontiguousarray(self._tri[:, 1] - self._tri[:, 0])
        self._e2 = np.ascontiguousarray(self._tri[:, 2] - self._tri[:, 0])
        used = self._tri.reshape(-1, 3)
        self._lo = used.min(axis=0) if len(used) else np.zeros(3)
        hi = used.max(axis=0) if len(used) else np.ones(3)
        extent = np.maximum(hi - self._lo, 0.0)
        size = float(np.linalg.norm(extent)) or 1.0
        self._eps = REL_EPS * size
        self._cell = self._cell_size(extent, size)
        while True:  # coarsen until the triangles' boxes cover a bounded number of cells
            self._res = np.maximum(np.ceil(extent / self._cell).astype(np.int64), 1)
            if self._binned_count() <= GRID_BIN_BUDGET_PER_FACE * len(self._tri) + GRID_BIN_SLACK:
                break
            self._cell *= 1.5
        self._start, self._items = self._bin_triangles()

    def _cell_size(self, extent: F64, size: float) -> float:
        """Cell edge: triangles' mean box size scaled for the target occupancy, capped."""
        if len(self._tri) == 0:
            return size
        # a cell the surface crosses holds about 1.5 cell^2 of it
        area = float(np.mean(triangle_areas(self._tri)))
        cell = max(float(np.sqrt(GRID_TRIANGLES_PER_CELL * area / 1.5)), REL_EPS * size)
        return max(cell, float(extent.max()) / GRID_MAX_CELLS, TINY)

    def _cells(self, pts: F64) -> I64:
        """(k, 3) cell coordinates of points, clipped into the grid."""
        c = np.floor((pts - self._lo) / self._cell).astype(np.int64)
        return np.asarray(np.clip(c, 0, self._res - 1), np.int64)

    def _flat(self, c: I64) -> I64:
        return np.asarray((c[:, 0] * self._res[1] + c[:, 1]) * self._res[2] + c[:, 2], np.int64)

    def _binned_count(self) -> int:
        """How many (cell, triangle) entries binning at the current cell size makes."""
        if len(self._tri) == 0:
            return 0
        span = (self._cells(self._tri.max(axis=1) + self._eps)
                - self._cells(self._tri.min(axis=1) - self._eps) + 1)
        return int(span.prod(axis=1).sum())

    def _bin_triangles(self) -> tuple[I64, I64]:
        """CSR of cell -> triangles whose box overlaps it: (cells + 1,) starts and items."""
        n_cells = int(np.prod(self._res))
        if len(self._tri) == 0:
            return np.zeros(n_cells + 1, np.int64), np.zeros(0, np.int64)
        clo = self._cells(self._tri.min(axis=1) - self._eps)
        span = self._cells(self._tri.max(axis=1) + self._eps) - clo + 1
        count = span.prod(axis=1)
        tri = np.repeat(np.arange(len(self._tri)), count)
        k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        sx, sy = span[tri, 0], span[tri, 1]
        cell = clo[tri] + np.stack([k % sx, (k // sx) % sy, k // (sx * sy)], axis=1)
        flat = self._flat(cell)
        order = np.argsort(flat, kind="stable")
        start = np.zeros(n_cells + 1, np.int64)
        np.cumsum(np.bincount(flat, minlength=n_cells), out=start[1:])
        return start, np.asarray(tri[order], np.int64)

    def _clip(self, origins: F64, dirs: F64, reach: F64) -> tuple[F64, F64]:
        """Entry and exit distances of each ray within the grid box and [0, reach]."""
        hi = self._lo + self._res * self._cell
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            t1, t2 = (self._lo - self._eps - origins) * inv, (hi + self._eps - origins) * inv
        t1 = np.where(np.isnan(t1), -np.inf, t1)
        t2 = np.where(np.isnan(t2), np.inf, t2)
        near = np.maximum(np.minimum(t1, t2).max(axis=1), 0.0)
        far = np.minimum(np.maximum(t1, t2).min(axis=1), reach)
        return near, far

    def _hits(self, origins: F64, dirs: F64, reach: F64) -> tuple[I64, F64, I64]:
        """All hits with 0 < t <= reach: (ray, t, triangle), sorted by ray then t."""
        rays, ts, tris = [], [], []
        near, far = self._clip(origins, dirs, reach)
        steps = np.where(far >= near, np.ceil((far - near) / self._cell).astype(np.int64) + 1, 0)
        lo = 0
        bounds = np.cumsum(steps)
        while lo < len(origins):
            hi = int(np.searchsorted(bounds, bounds[lo] - steps[lo] + GRID_STEP_BUDGET, "right"))
            hi = max(hi, lo + 1)
            r, t, f = self._batch(np.arange(lo, hi), origins, dirs, near, far, steps)
            rays.append(r)
            ts.append(t)
            tris.append(f)
            lo = hi
        ray, t, tri = np.concatenate(rays), np.concatenate(ts), np.concatenate(tris)
        order = np.lexsort((t, ray))
        return ray[order], t[order], tri[order]

    def _batch(self, idx: I64, origins: F64, dirs: F64, near: F64, far: F64, steps: I64
               ) -> tuple[I64, F64, I64]:
        """Hits of the rays ``idx``: candidate triangles from every cell along each path."""
        key = self._walk(idx, origins, dirs, near, far)
        n_cells = int(np.prod(self._res))
        cray, cell = key // n_cells, key % n_cells
        count = self._start[cell + 1] - self._start[cell]
        out_r, out_t, out_f = [], [], []
        bounds = np.cumsum(count)
        lo = 0
        while lo < len(cell):
            hi = max(int(np.searchsorted(bounds, bounds[lo] - count[lo] + GRID_PAIR_BUDGET,
                                         "right")), lo + 1)
            c = count[lo:hi]
            pr = np.repeat(cray[lo:hi], c)
            j = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            pf = self._items[np.repeat(self._start[cell[lo:hi]], c) + j]
            t, ok = self._intersect(origins[pr], dirs[pr], pf)
            ok &= (t > 0.0) & (t <= far[pr] + self._eps)
            out_r.append(pr[ok])
            out_t.append(t[ok])
            out_f.append(pf[ok])
            lo = hi
        if not out_r:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
        return np.concatenate(out_r), np.concatenate(out_t), np.concatenate(out_f)

    def _walk(self, idx: I64, origins: F64, dirs: F64, near: F64, far: F64) -> I64:
        """Sorted distinct keys ray * cells + cell of every cell each ray's path crosses
        (3D DDA, Amanatides and Woo, all rays of the batch at once)."""
        live = far[idx] >= near[idx]
        ray = idx[live]
        d = dirs[ray]
        t_end = far[ray]
        cell = self._cells(origins[ray] + near[ray][:, None] * d)
        step = np.where(d > 0.0, 1, -1).astype(np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            delta = np.where(d != 0.0, self._cell / np.abs(d), np.inf)
            bound = self._lo + (cell + (step > 0)) * self._cell
            t_next = np.where(d != 0.0, (bound - origins[ray]) / d, np.inf)
        n_cells = int(np.prod(self._res))
        keys: list[I64] = []
        rows = np.arange(len(ray))
        while len(ray):
            keys.append(ray * n_cells + self._flat(cell))
            axis = np.argmin(t_next, axis=1)
            t_cur = t_next[rows, axis]
            cell[rows, axis] += step[rows, axis]
            t_next[rows, axis] += delta[rows, axis]
            c = cell[rows, axis]
            go = (t_cur <= t_end) & (c >= 0) & (c < self._res[axis])
            ray, d, t_end, cell, step = ray[go], d[go], t_end[go], cell[go], step[go]
            delta, t_next = delta[go], t_next[go]
            rows = np.arange(len(ray))
        if not keys:
            return np.zeros(0, np.int64)
        return _sorted_unique(np.concatenate(keys))

    def _intersect(self, o: F64, d: F64, f: I64) -> tuple[F64, BoolA]:
        """Moller-Trumbore distance along each ray to its triangle, and whether it hits
        (edges inclusive; the barycentric u test runs first and culls most pairs)."""
        tol = 1e-12
        v0, e1, e2 = self._v0[f], self._e1[f], self._e2[f]
        p = cross_rows(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        inv = 1.0 / np.where(np.abs(det) > TINY, det, np.inf)
        s = o - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        t = np.full(len(f), -1.0)
        keep = np.flatnonzero((u >= -tol) & (u <= 1.0 + tol) & (inv != 0.0))
        q = cross_rows(s[keep], e1[keep])
        v = np.einsum("ij,ij->i", d[keep], q) * inv[keep]
        hit = (v >= -tol) & (u[keep] + v <= 1.0 + tol)
        t[keep[hit]] = np.einsum("ij,ij->i", e2[keep[hit]], q[hit]) * inv[keep[hit]]
        return t, t > 0.0

    def _dedupe(self, ray: I64, t: F64) -> BoolA:
        """Keep one of hits closer than the tolerance on the same ray (a shared edge)."""
        keep = np.ones(len(ray), bool)
        if len(ray) > 1:
            keep[1:] = (ray[1:] != ray[:-1]) | (np.diff(t) > self._eps)
        return keep

    def intersects_location(self, ray_origins: Any, ray_directions: Any,
                            multiple_hits: bool = True, **_: Any) -> tuple[F64, I64, I64]:
        """trimesh's interface: (hit points (h, 3), ray index (h,), triangle index (h,))."""
        o = np.asarray(ray_origins, np.float64).reshape(-1, 3)
        d = np.asarray(ray_directions, np.float64).reshape(-1, 3)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), TINY)
        ray, t, tri = self._hits(o, d, np.full(len(o), np.inf))
        keep = self._dedupe(ray, t)
        if not multiple_hits:
            keep &= np.concatenate([[True], ray[1:] != ray[:-1]]) if len(ray) else keep
        ray, t, tri = ray[keep], t[keep], tri[keep]
        return o[ray] + t[:, None] * d[ray], ray, tri

    def occluded(self, start: F64, direction: F64, reach: F64) -> BoolA:
        """(r,) True where a unit ray meets a triangle within ``reach``."""
        ray, _, _ = self._hits(np.asarray(start, np.float64), np.asarray(direction, np.float64),
                               np.asarray(reach, np.float64))
        out = np.zeros(len(start), bool)
        out[ray] = True
        return out


def cross_rows(a: F64, b: F64) -> F64:
    """Row-wise cross products of (k, 3) arrays (np.cross's values, without its overhead)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _sorted_unique(a: I64) -> I64:
    """Sorted distinct values of an integer array (sort-based)."""
    s = np.sort(a, axis=None)
    keep = np.ones(len(s), bool)
    keep[1:] = s[1:] != s[:-1]
    return np.asarray(s[keep], np.int64)
