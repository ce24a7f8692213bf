"""Triangulation stage: constrained Delaunay triangulation of the resampled outline.

Every ring is resampled uniformly by arc length, about ``options.outline_points`` samples
in all, shared by perimeter. Each polygon of the outline (all of them, for a
MultiPolygon) is triangulated by GEOS's constrained Delaunay triangulation without
interior points; the triangulations are concatenated and stay disconnected from each
other. Triangles are classified by their count of outline edges.
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from autoragdoll.pipeline.errors import DegenerateSilhouette
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Silhouette, Triangulation, frozen_array

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

MIN_RING_POINTS = 4  # rings that would get fewer samples are dropped (holes) or padded
MAX_REFINE = 4  # times a resampled polygon that came out invalid is resampled 2x finer
MATCH_TOL = 1e-9  # relative distance of a CDT corner to its sample (exact in practice)
# The CDT runs on coordinates normalised to the outline's box and rounded to this many
# digits, so the same outline at another scale or place gets the same triangles (Delaunay
# ties among co-circular samples otherwise break by floating-point noise).
GRID_DIGITS = 9
STAGE = "triangulation"


def run(sil: Silhouette, *, options: PipelineOptions) -> Triangulation:
    """CDT of the silhouette resampled to about ``options.outline_points`` samples."""
    rings = [np.asarray(r, np.float64) for r in sil.rings]
    if not rings:
        raise DegenerateSilhouette("the silhouette has no rings", stage=STAGE)
    counts = ring_counts(rings, np.asarray(sil.ring_is_hole, bool), options.outline_points)
    polys = [_polygon(rings, counts, np.asarray(sil.ring_polygon), np.asarray(sil.ring_is_hole),
                      k) for k in np.unique(sil.ring_polygon)]
    polys = [p for p in polys if p is not None]
    if not polys:
        raise DegenerateSilhouette("no outline polygon survived resampling", stage=STAGE)
    return _triangulate(polys, sil, _arc_step(rings, counts))


def ring_counts(rings: list[F64], is_hole: NDArray[np.bool_], total: int) -> I64:
    """Samples per ring, by perimeter; 0 for holes too small for MIN_RING_POINTS.

    Exteriors keep at least MIN_RING_POINTS so that no polygon vanishes.
    """
    length = np.array([_perimeter(r) for r in rings])
    keep = np.ones(len(rings), bool)
    while True:  # dropping rings only grows the others' share: two passes at most
        share = np.rint(total * length / max(length[keep].sum(), 1e-300)).astype(np.int64)
        kept = keep & ((share >= MIN_RING_POINTS) | ~is_hole)
        if (kept == keep).all():
            break
        keep = kept
    counts = np.where(keep, np.maximum(share, MIN_RING_POINTS), 0)
    return counts.astype(np.int64)


def _perimeter(ring: F64) -> float:
    return float(np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1).sum())


def resample_ring(ring: F64, count: int) -> F64:
    """(count, 2) points evenly spaced by arc length along the closed ``ring``."""
    closed = np.vstack([ring, ring[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(count) * (cum[-1] / count)
    out: F64 = np.stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])], 1)
    return out


def _polygon(rings: list[F64], counts: I64, ring_polygon: I64, is_hole: NDArray[np.bool_],
             k: int) -> shapely.Polygon | None:
    """Resampled polygon ``k``: exterior plus the holes that stay valid inside it."""
    idx = np.flatnonzero(ring_polygon == k)
    ext = [i for i in idx if not is_hole[i]][0]
    shell = _valid_ring(rings[ext], int(counts[ext]))
    if shell is None:
        return None
    accepted: list[shapely.Polygon] = []
    for h in idx[is_hole[idx] & (counts[idx] > 0)]:
        hole = _valid_ring(rings[h], int(counts[h]))
        if hole is not None and shell.contains(hole) and not any(
                hole.intersects(a) for a in accepted):
            accepted.append(hole)
    return shapely.Polygon(shell.exterior, [a.exterior for a in accepted])


def _valid_ring(ring: F64, count: int) -> shapely.Polygon | None:
    """A simple polygon resampled from ``ring``, refined while it self-intersects."""
    for _ in range(MAX_REFINE + 1):
        poly = shapely.Polygon(resample_ring(ring, count))
        if poly.is_valid and poly.area > 0:
            return poly
        count *= 2
    return None


def _arc_step(rings: list[F64], counts: I64) -> float:
    """Mean arc-length step of the resampling over the kept rings."""
    kept = counts > 0
    return float(sum(_perimeter(r) for r, k in zip(rings, kept, strict=True) if k) / counts.sum())


def _triangulate(polys: list[shapely.Polygon], sil: Silhouette, spacing: float) -> Triangulation:
    """Concatenated CDTs of the polygons with neighbours, classes and vertex links."""
    points, outline = _samples(polys)
    origin, scale = points.min(axis=0), max(float(np.ptp(points, axis=0).max()), 1e-300)

    def normalised(xy: F64) -> F64:
        return np.asarray(np.round((xy - origin) / scale, GRID_DIGITS), np.float64)

    tree = cKDTree(normalised(points))
    tris = []
    for poly in polys:
        cdt = shapely.constrained_delaunay_triangles(shapely.transform(poly, normalised))
        corners = shapely.get_coordinates(shapely.get_parts(cdt)).reshape(-1, 4, 2)[:, :3]
        dist, idx = tree.query(corners.reshape(-1, 2))
        if dist.size and dist.max() > MATCH_TOL:
            raise DegenerateSilhouette(
                f"CDT added a point {dist.max() * scale:.3g} away from every sample", stage=STAGE)
        tris.append(idx.reshape(-1, 3))
    triangles = _ccw(points, np.concatenate(tris).astype(np.int64))
    neighbors, on_outline = _neighbors(triangles, outline, len(points))
    kinds = on_outline.sum(axis=1)
    return Triangulation(
        points=frozen_array(points, np.float64),
        triangles=frozen_array(triangles, np.int64),
        neighbors=frozen_array(neighbors, np.int64),
        kinds=frozen_array(kinds, np.int64),
        spacing=spacing,
        point_vertex=frozen_array(_point_vertex(points, sil), np.int64),
    )


def _samples(polys: list[shapely.Polygon]) -> tuple[F64, I64]:
    """All ring samples (p, 2) and the (e, 2) outline edges between consecutive samples."""
    pts, edges, start = [], [], 0
    for poly in polys:
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords, np.float64)[:-1]
            i = np.arange(len(xy)) + start
            pts.append(xy)
            edges.append(np.stack([i, np.roll(i, -1)], axis=1))
            start += len(xy)
    return np.concatenate(pts), np.concatenate(edges).astype(np.int64)


def _ccw(points: F64, tri: I64) -> I64:
    """Triangles reordered counter-clockwise."""
    p = points[tri]
    cross = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (
        p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
    out = tri.copy()
    out[cross < 0] = tri[cross < 0][:, [0, 2, 1]]
    return out


def _neighbors(tri: I64, outline: I64, n: int) -> tuple[I64, NDArray[np.bool_]]:
    """(t, 3) triangle across edge i (corners i, i+1), -1 at the outline; outline flags."""
    a, b = tri, np.roll(tri, -1, axis=1)
    key = (np.minimum(a, b) * n + np.maximum(a, b)).ravel()
    on_outline = np.isin(key, np.minimum(outline[:, 0], outline[:, 1]) * n
                         + np.maximum(outline[:, 0], outline[:, 1])).reshape(tri.shape)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    pair = np.flatnonzero(ks[1:] == ks[:-1])
    flat = np.full(key.size, -1, np.int64)
    flat[order[pair]] = order[pair + 1] // 3
    flat[order[pair + 1]] = order[pair] // 3
    neighbors = flat.reshape(tri.shape)
    neighbors[on_outline] = -1
    return neighbors, on_outline


def _point_vertex(points: F64, sil: Silhouette) -> I64:
    """Mesh vertex of the silhouette ring point nearest to each sample."""
    ring_pts = np.concatenate([np.asarray(r, np.float64) for r in sil.rings])
    if not sil.ring_vertex:
        return np.full(len(points), -1, np.int64)
    ring_vertex = np.concatenate([np.asarray(v, np.int64) for v in sil.ring_vertex])
    _, idx = cKDTree(ring_pts).query(points)
    out: I64 = ring_vertex[idx]
    return out
