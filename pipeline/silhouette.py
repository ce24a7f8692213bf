"""Silhouette stage: the outline of the projected rigged mesh in image coordinates.

``contour`` (default) is exact: the boundary of the union of the projected faces lies on
the mesh edges whose adjacent faces all project to one side of them (front/back contour
edges and open borders). Those edges are noded and polygonised into the cells of their
planar arrangement; a cell belongs to the outline iff a projected face covers its interior
point. ``alpha`` is the 2014 report's optimal alpha shape (CGAL convention: alpha is the
squared radius) on area-uniform surface samples.

Every polygon of the outline is kept (floating props give a MultiPolygon); polygons
smaller than SLIVER_SHARE of the total area are dropped, and holes smaller than HOLE_SHARE
are filled. A gap between limbs worth a loop in the axis (hands on hips, a cup's handle, a
chair's back) is larger; the thin slivers a side view leaves between a four-legged animal's
near and far legs are not, and the axis would loop around them instead of running down to
the feet.
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Delaunay, QhullError, cKDTree

from autoragdoll.pipeline import geometry
from autoragdoll.pipeline.errors import DegenerateSilhouette
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.projection import rigged_faces, surface_samples, used_vertices
from autoragdoll.pipeline.results import Mesh, Projection, Silhouette, frozen_array

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SLIVER_SHARE = 1e-4  # polygons below this share of the outline area are dropped
HOLE_SHARE = 5e-3  # holes below this share of the outline area are filled
DEGENERATE_SHARE = 1e-6  # outline area below this share of the squared extent is degenerate
FACE_AREA_EPS = 1e-14  # projected faces below this share of the squared extent are edge-on
NEAR_VERTICES = 4  # nearest vertices whose faces are tried first for a cell probe
WIDER_VERTICES = 48  # ...then, for the probes those miss, this many (before every face)
EXHAUSTIVE_TREE_MIN = 64  # uncovered probes above this count use an R-tree, not a scan
ALPHA_SAMPLES = 20_000  # surface samples for the alpha shape
GAP_CIRCLES = 4.0  # alpha-shape holes below this many alpha-circle areas are filled
STAGE = "silhouette"


def run(mesh: Mesh, proj: Projection, *, options: PipelineOptions) -> Silhouette:
    """Outline of the rigged part of ``mesh`` seen along ``proj``'s view direction."""
    _, faces = rigged_faces(mesh)
    pts = np.asarray(proj.points, np.float64)
    used = used_vertices(faces, len(pts))
    extent = float(geometry.extent(pts[used]).max()) if len(used) else 0.0
    if not extent > 0:
        raise DegenerateSilhouette("the rigged part projects to a single point", stage=STAGE)
    trees = _VertexTrees(pts)
    if options.silhouette == "alpha":
        sample = _projected_samples(mesh, faces, proj, np.random.default_rng(options.seed))
        geom, alpha = alpha_shape(sample)
    else:
        geom, alpha = contour_outline(pts, faces, extent, trees), 0.0
    geom = _clean(geom, extent)
    return _assemble(geom, trees.over(used), used, options.silhouette, alpha)


class _VertexTrees:
    """A k-d tree over some of the projected vertices (sorted ids), kept for the next ask
    of the same ids (the faces seen not edge-on usually use every rigged vertex)."""

    def __init__(self, points: F64) -> None:
        self.points = points
        self._used: I64 | None = None
        self._tree: cKDTree | None = None

    def over(self, used: I64) -> cKDTree:
        if self._tree is None or self._used is None or not np.array_equal(used, self._used):
            # sliding-midpoint splits, bounds not shrunk to the points: half the build's
            # cost, and a query's nearest vertices are the same
            self._used, self._tree = used, cKDTree(self.points[used], balanced_tree=False,
                                                   compact_nodes=False)
        return self._tree


def contour_outline(points: F64, faces: I64, extent: float,
                    trees: _VertexTrees | None = None) -> shapely.Geometry:
    """Exact union of the projected triangles ``points[faces]`` as a (Multi)Polygon."""
    faces, area = _visible_faces(points, faces, extent)
    if len(faces) == 0:
        raise DegenerateSilhouette("every rigged face is seen edge-on", stage=STAGE)
    edges = _contour_edges(points, faces, area > 0)
    lines = shapely.linestrings(points[edges])
    cells = np.asarray(shapely.get_parts(shapely.polygonize(shapely.get_parts(
        shapely.union_all(lines)))))
    cells = cells[shapely.area(cells) > 0]
    if len(cells) == 0:
        raise DegenerateSilhouette("the contour edges enclose no area", stage=STAGE)
    inside = _covered(shapely.point_on_surface(cells), points, faces,
                      trees if trees is not None else _VertexTrees(points))
    return shapely.coverage_union_all(cells[inside])


def _visible_faces(points: F64, faces: I64, extent: float) -> tuple[I64, F64]:
    """Faces whose projection has non-negligible area, and their signed projected areas
    (twice the area, positive counter-clockwise)."""
    x, y = (np.ascontiguousarray(points[:, k]) for k in range(2))
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    x0, y0 = x[f0], y[f0]
    area = (x[f1] - x0) * (y[f2] - y0)  # _cross(p1 - p0, p2 - p0), one coordinate at a time
    area -= (y[f1] - y0) * (x[f2] - x0)
    keep = np.abs(area) > FACE_AREA_EPS * extent**2
    if keep.all():
        return faces, area
    return faces[keep], area[keep]


def _cross(a: F64, b: F64) -> F64:
    out: F64 = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _contour_edges(points: F64, faces: I64, ccw: NDArray[np.bool_]) -> I64:
    """(k, 2) edges (lo, hi), sorted, with projected faces on at most one side: the
    outline's candidates. ``ccw`` is each face's orientation in the image.

    A face lies left of its edge lo -> hi when it runs counter-clockwise with lo before hi
    (or clockwise with hi before lo). The faces are visible ones, whose area is far above
    rounding (FACE_AREA_EPS), so that side is their orientation's, whichever corner
    measures it.
    """
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    left = np.repeat(ccw, 3) == (a < b)
    width = int(points.shape[0]) + 1
    # edge key times 4 plus 1 (a face on its left) or 2 (on its right): one sort groups
    # the edges with their sides in ascending order
    coded = np.sort((np.minimum(a, b) * width + np.maximum(a, b)) * 4 + np.where(left, 1, 2))
    key = coded >> 2
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    ends = np.append(starts[1:], len(key)) - 1
    both = ((coded[starts] & 3) == 1) & ((coded[ends] & 3) == 2)
    edge = key[starts[~both]]
    return np.stack([edge // width, edge % width], axis=1)


def _covered(probes: NDArray[np.object_], points: F64, faces: I64, trees: _VertexTrees
             ) -> NDArray[np.bool_]:
    """Whether each probe point lies in some projected face.

    Faces around the probe's NEAR_VERTICES nearest vertices are tried first, then around
    its WIDER_VERTICES nearest for the probes those miss; probes left uncovered (holes, or
    faces much larger than their neighbours) get an exhaustive box search. Every test is
    exact, so the tiers change the cost, never the answer.
    """
    q = shapely.get_coordinates(probes)
    covered = _covered_near(q, points, faces, trees, NEAR_VERTICES)
    rest = np.flatnonzero(~covered)
    if len(rest):
        covered[rest] = _covered_near(q[rest], points, faces, trees, WIDER_VERTICES)
        rest = rest[~covered[rest]]
    if len(rest):
        covered[rest] = _covered_exhaustive(q[rest], points, faces)
    return covered


def _covered_near(q: F64, points: F64, faces: I64, trees: _VertexTrees, near_vertices: int
                  ) -> NDArray[np.bool_]:
    """Probe-in-face test against the faces incident to each probe's ``near_vertices``
    nearest vertices."""
    used = used_vertices(faces, len(points))
    k = min(near_vertices, len(used))
    _, near = trees.over(used).query(q, k=k)
    near = used[np.asarray(near).reshape(len(q), k)]
    corners = faces.ravel()
    order = _stable_argsort(corners, len(points))
    start = np.searchsorted(corners[order], np.arange(len(points) + 1))
    verts = near.ravel()
    counts = start[verts + 1] - start[verts]
    probe = np.repeat(np.repeat(np.arange(len(q)), k), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    face = order[np.repeat(start[verts], counts) + offsets] // 3
    hit = _in_triangle(q[probe], points[faces[face]])
    covered = np.zeros(len(q), bool)
    covered[probe[hit]] = True
    return covered


def _stable_argsort(values: I64, bound: int) -> I64:
    """np.argsort(values, kind="stable") of integers in [0, bound): one sort of the
    distinct keys value * len + index (no argsort)."""
    n = len(values)
    if bound * max(n, 1) >= 2**62:
        return np.asarray(np.argsort(values, kind="stable"), np.int64)
    return np.asarray(np.sort(values * np.int64(n) + np.arange(n)) % max(n, 1), np.int64)


def _covered_exhaustive(q: F64, points: F64, faces: I64) -> NDArray[np.bool_]:
    """Probe-in-face test against every face whose bounding box holds the probe."""
    corner = [points[faces[:, k]] for k in range(3)]
    lo = np.minimum(np.minimum(corner[0], corner[1]), corner[2])  # the faces' boxes
    hi = np.maximum(np.maximum(corner[0], corner[1]), corner[2])
    if len(q) > EXHAUSTIVE_TREE_MIN:
        boxes = shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])
        face_idx, probe_idx = shapely.STRtree(shapely.points(q)).query(boxes)
        hit = _in_triangle(q[probe_idx], points[faces[face_idx]])
        covered = np.zeros(len(q), bool)
        covered[probe_idx[hit]] = True
        return covered
    (x0, y0), (x1, y1) = (np.ascontiguousarray(b.T) for b in (lo, hi))
    out = np.zeros(len(q), bool)
    for i, p in enumerate(q):
        cand = np.flatnonzero((x0 <= p[0]) & (y0 <= p[1]) & (x1 >= p[0]) & (y1 >= p[1]))
        out[i] = bool(_in_triangle(np.broadcast_to(p, (len(cand), 2)),
                                   points[faces[cand]]).any())
    return out


def _in_triangle(p: F64, tri: F64) -> NDArray[np.bool_]:
    """Whether points (k, 2) lie in (or on) triangles (k, 3, 2) of either orientation."""
    d = [_cross(tri[:, (i + 1) % 3] - tri[:, i], p - tri[:, i]) for i in range(3)]
    out = ((d[0] >= 0) & (d[1] >= 0) & (d[2] >= 0)) | ((d[0] <= 0) & (d[1] <= 0) & (d[2] <= 0))
    return np.asarray(out, dtype=np.bool_)


def _projected_samples(mesh: Mesh, faces: I64, proj: Projection,
                       rng: np.random.Generator) -> F64:
    """(ALPHA_SAMPLES, 2) area-uniform surface samples in image coordinates."""
    pts = surface_samples(np.asarray(mesh.vertices, np.float64), faces, ALPHA_SAMPLES, rng)
    out: F64 = pts @ np.asarray(proj.basis, np.float64)[:2].T
    return out


def alpha_shape(points: F64) -> tuple[shapely.Geometry, float]:
    """Optimal alpha shape of 2D points and its alpha (squared radius).

    The smallest alpha whose shape is one edge-connected component holding every point.
    """
    try:
        dt = Delaunay(np.unique(points, axis=0))
    except QhullError as err:
        raise DegenerateSilhouette(f"samples span no area: {str(err).splitlines()[0]}",
                                   stage=STAGE) from err
    tri = dt.points[dt.simplices]
    radius = _circumradius(tri)
    order = np.unique(radius)
    lo, hi = 0, len(order) - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if _alpha_ok(dt, radius <= order[mid]):
            hi = mid
        else:
            lo = mid + 1
    keep = radius <= order[lo]
    alpha = float(order[lo] ** 2)
    return _fill_gaps(_kept_union(dt, keep), alpha), alpha


def _kept_union(dt: Delaunay, keep: NDArray[np.bool_]) -> shapely.Geometry:
    """Union of the kept Delaunay triangles, built from their boundary edges.

    A polygonised cell is solid iff its counter-clockwise exterior runs along a boundary
    edge in the direction that has a kept triangle on its left.
    """
    edges = _left_boundary_edges(dt, keep)
    cells = np.asarray(shapely.get_parts(shapely.polygonize(shapely.linestrings(dt.points[edges]))))
    cells = shapely.orient_polygons(cells)
    ring = shapely.get_exterior_ring(cells)
    first = shapely.get_coordinates(shapely.get_point(ring, 0))
    second = shapely.get_coordinates(shapely.get_point(ring, 1))
    index = {tuple(dt.points[v]): int(v) for v in np.unique(edges)}
    directed = {(int(a), int(b)) for a, b in edges}
    inside = np.array([(index[tuple(p)], index[tuple(q)]) in directed
                       for p, q in zip(first, second, strict=True)], bool)
    return shapely.coverage_union_all(cells[inside])


def _left_boundary_edges(dt: Delaunay, keep: NDArray[np.bool_]) -> I64:
    """(k, 2) directed boundary edges of the kept triangles, each with its triangle on the left."""
    idx = np.flatnonzero(keep)
    nb = dt.neighbors[idx]
    t, i = np.nonzero((nb < 0) | ~keep[np.maximum(nb, 0)])
    simp = dt.simplices[idx[t]]
    rows = np.arange(len(t))
    a, b = simp[rows, (i + 1) % 3], simp[rows, (i + 2) % 3]
    tri = dt.points[simp]
    ccw = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) > 0
    return np.stack([np.where(ccw, a, b), np.where(ccw, b, a)], axis=1).astype(np.int64)


def _fill_gaps(geom: shapely.Geometry, alpha: float) -> shapely.Geometry:
    """Fill holes smaller than GAP_CIRCLES alpha-circles: sampling gaps, not real holes."""
    limit = GAP_CIRCLES * np.pi * alpha
    polys = [
        shapely.Polygon(p.exterior, [h for h in p.interiors if shapely.Polygon(h).area > limit])
        for p in shapely.get_parts(geom) if isinstance(p, shapely.Polygon)
    ]
    return shapely.union_all(polys)


def _circumradius(tri: F64) -> F64:
    a = np.linalg.norm(tri[:, 1] - tri[:, 2], axis=1)
    b = np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1)
    c = np.linalg.norm(tri[:, 0] - tri[:, 1], axis=1)
    twice_area = np.abs(_cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    out: F64 = np.where(twice_area > 0, a * b * c / (2.0 * np.maximum(twice_area, 1e-300)), np.inf)
    return out


def _alpha_ok(dt: Delaunay, keep: NDArray[np.bool_]) -> bool:
    """True when the kept triangles touch every point and form one edge-connected piece."""
    simplices = dt.simplices[keep]
    if len(np.unique(simplices)) < len(dt.points):
        return False
    idx = np.flatnonzero(keep)
    local = np.full(len(keep), -1, np.int64)
    local[idx] = np.arange(len(idx))
    nb = local[dt.neighbors[idx]]
    rows = np.repeat(np.arange(len(idx)), 3)
    ok = nb.ravel() >= 0
    graph = coo_matrix((np.ones(int(ok.sum())), (rows[ok], nb.ravel()[ok])),
                       shape=(len(idx), len(idx)))
    count, _ = connected_components(graph, directed=False)
    return bool(count == 1)


def _clean(geom: shapely.Geometry, extent: float) -> shapely.Geometry:
    """Valid polygons only, without slivers or small holes; raises on a (near) zero-area
    outline."""
    geom = shapely.make_valid(geom)
    polys = [p for p in shapely.get_parts(geom) if isinstance(p, shapely.Polygon)]
    total = sum(p.area for p in polys)
    if not total > DEGENERATE_SHARE * extent**2:
        raise DegenerateSilhouette(
            f"outline area {total:.3g} is below {DEGENERATE_SHARE:g} of the squared extent "
            f"{extent:.3g}", stage=STAGE)
    tol, hole_tol = SLIVER_SHARE * total, HOLE_SHARE * total
    kept = [
        shapely.Polygon(p.exterior, [h for h in p.interiors if shapely.Polygon(h).area > hole_tol])
        for p in polys if p.area > tol
    ]
    kept.sort(key=lambda p: -p.area)
    return shapely.MultiPolygon(kept) if len(kept) > 1 else kept[0]


def _assemble(geom: shapely.Geometry, tree: cKDTree, used: I64, method: str,
              alpha: float) -> Silhouette:
    """Split the outline into oriented rings and attach the nearest vertex (of ``used``, the
    points of ``tree``) of each point."""
    rings, ring_poly, holes, ring_vertex = [], [], [], []
    for k, poly in enumerate(shapely.get_parts(geom)):
        poly = shapely.orient_polygons(poly)
        for j, ring in enumerate([poly.exterior, *poly.interiors]):
            xy = frozen_array(np.asarray(ring.coords, np.float64)[:-1], np.float64)
            rings.append(xy)
            ring_poly.append(k)
            holes.append(j > 0)
            ring_vertex.append(frozen_array(used[tree.query(xy)[1]], np.int64))
    return Silhouette(
        rings=tuple(rings),
        ring_polygon=frozen_array(ring_poly, np.int64),
        ring_is_hole=frozen_array(holes, np.bool_),
        area=float(geom.area),
        method=method,
        alpha=alpha,
        geometry=geom,
        ring_vertex=tuple(ring_vertex),
    )
