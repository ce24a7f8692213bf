"""Silhouette stage: exact contour vs brute-force union, alpha shape, holes, props, errors."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import shapely
import trimesh
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import projection, samples, silhouette
from autoragdoll.pipeline.errors import DegenerateSilhouette
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Mesh, Projection, Silhouette, frozen_array

CONTOUR, ALPHA = PipelineOptions(), PipelineOptions(silhouette="alpha")


def make_mesh(tm: trimesh.Trimesh, rig: np.ndarray | None = None) -> Mesh:
    v = np.asarray(tm.vertices, np.float64)
    return Mesh(
        vertices=frozen_array(v), faces=frozen_array(tm.faces, np.int64),
        normals=frozen_array(np.zeros_like(v)), uv=None, color=None,
        component=frozen_array(np.zeros(len(v)), np.int64),
        rig_mask=frozen_array(np.ones(len(v), bool) if rig is None else rig),
        up=frozen_array([0.0, 1.0, 0.0]),
    )


def view_along_z(mesh: Mesh) -> Projection:
    """A fixed front view (d = +Z) so that a test controls what is seen."""
    v = np.asarray(mesh.vertices)
    return Projection(basis=frozen_array(np.eye(3)), points=frozen_array(v[:, :2]),
                      depth=frozen_array(v[:, 2]), area=0.0, pca_area=0.0)


def brute_force_union(mesh: Mesh, proj: Projection) -> shapely.Geometry:
    """Reference outline: shapely union of every rigged projected triangle."""
    f = np.asarray(mesh.faces)
    f = f[np.asarray(mesh.rig_mask)[f].all(axis=1)]
    tri = shapely.polygons(np.asarray(proj.points)[f])
    return shapely.union_all(tri[shapely.area(tri) > 0])


@functools.cache
def _sample(name: str, method: str = "contour") -> tuple[Mesh, Projection, Silhouette]:
    mesh = samples.to_mesh(samples.make(name))
    proj = projection.run(mesh, options=CONTOUR)
    opts = ALPHA if method == "alpha" else CONTOUR
    return mesh, proj, silhouette.run(mesh, proj, options=opts)


def _iou(a: shapely.Geometry, b: shapely.Geometry) -> float:
    return float(a.intersection(b).area / a.union(b).area)


@pytest.mark.parametrize("name", samples.NAMES)
def test_contour_matches_brute_force_union(name: str) -> None:
    mesh, proj, sil = _sample(name)
    ref = brute_force_union(mesh, proj)
    assert sil.method == "contour" and sil.alpha == 0.0
    assert abs(sil.area - ref.area) < 0.01 * ref.area
    assert _iou(sil.geometry, ref) > 0.999


@pytest.mark.parametrize("name", samples.NAMES)
def test_alpha_shape_close_to_contour(name: str) -> None:
    _, _, contour = _sample(name)
    _, _, alpha = _sample(name, "alpha")
    assert alpha.method == "alpha" and alpha.alpha > 0
    assert len(shapely.get_parts(alpha.geometry)) == 1
    assert _iou(alpha.geometry, contour.geometry) >= 0.9


def test_alpha_is_the_smallest_connected_covering_one() -> None:
    rng = np.random.default_rng(3)
    pts = rng.random((3000, 2)) * [4.0, 1.0]
    geom, alpha = silhouette.alpha_shape(pts)
    assert len(shapely.get_parts(geom)) == 1
    assert shapely.covers(geom.buffer(1e-9), shapely.points(pts)).all()
    # A radius just below the chosen one breaks connectivity or leaves a point out.
    from scipy.spatial import Delaunay
    dt = Delaunay(pts)
    radius = silhouette._circumradius(dt.points[dt.simplices])
    assert silhouette._alpha_ok(dt, radius <= np.sqrt(alpha))
    assert not silhouette._alpha_ok(dt, radius < np.sqrt(alpha))


@pytest.mark.parametrize("name", samples.NAMES)
def test_rings_oriented_and_linked_to_vertices(name: str) -> None:
    mesh, proj, sil = _sample(name)
    pts = np.asarray(proj.points)
    f = np.asarray(mesh.faces)
    longest = np.linalg.norm(pts[f] - pts[np.roll(f, 1, axis=1)], axis=2).max()
    assert len(sil.rings) == len(sil.ring_vertex) == len(sil.ring_polygon) == len(sil.ring_is_hole)
    for ring, hole, verts in zip(sil.rings, sil.ring_is_hole, sil.ring_vertex, strict=True):
        signed = shapely.LinearRing(ring).is_ccw
        assert signed != hole  # exteriors CCW, holes CW
        assert len(verts) == len(ring)
        gap = np.linalg.norm(pts[verts] - ring, axis=1)
        assert gap.max() <= longest  # ring points are projected vertices or edge crossings
        assert np.median(gap) < 1e-9  # ... mostly vertices
    assert not sil.ring_is_hole[0]


def test_torus_from_above_has_a_hole() -> None:
    mesh = make_mesh(trimesh.creation.torus(major_radius=1.0, minor_radius=0.25))
    proj = view_along_z(mesh)
    sil = silhouette.run(mesh, proj, options=CONTOUR)
    assert sil.ring_is_hole.tolist() == [False, True]
    assert abs(sil.area - brute_force_union(mesh, proj).area) < 1e-6
    assert abs(sil.area - np.pi * (1.25**2 - 0.75**2)) < 0.02 * sil.area


def test_separate_bodies_give_a_multipolygon_and_unrigged_are_ignored() -> None:
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(0.5, 0.5, 0.5)).apply_translation((3.0, 0.0, 0.0))
    c = trimesh.creation.box(extents=(2.0, 2.0, 2.0)).apply_translation((0.0, 5.0, 0.0))
    tm = trimesh.util.concatenate([a, b, c])
    rig = np.r_[np.ones(16, bool), np.zeros(8, bool)]
    mesh = make_mesh(tm, rig)
    sil = silhouette.run(mesh, view_along_z(mesh), options=CONTOUR)
    assert sil.ring_polygon.tolist() == [0, 1]
    assert abs(sil.area - 1.25) < 1e-9
    assert np.isin(np.concatenate(sil.ring_vertex), np.arange(16)).all()


def test_slivers_are_dropped() -> None:
    big = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    tiny = trimesh.creation.box(extents=(1e-3, 1e-3, 1e-3)).apply_translation((2.0, 0.0, 0.0))
    mesh = make_mesh(trimesh.util.concatenate([big, tiny]))
    sil = silhouette.run(mesh, view_along_z(mesh), options=CONTOUR)
    assert len(sil.rings) == 1 and abs(sil.area - 1.0) < 1e-9


def test_thin_holes_are_filled_and_gaps_between_limbs_kept() -> None:
    """Two bars side by side, parted by a sliver (0.3% of the outline), show no
    hole; the same bars 0.3 apart (a gap between limbs, 27%) keep theirs."""
    def frame(gap: float) -> Mesh:
        bars = [trimesh.creation.box(extents=(0.3, 3.0, 0.3)).apply_translation((x, 0.0, 0.0))
                for x in (-0.15 - gap / 2, 0.15 + gap / 2)]
        caps = [trimesh.creation.box(extents=(0.6 + gap, 0.3, 0.3)).apply_translation((0, y, 0))
                for y in (-1.35, 1.35)]
        return make_mesh(trimesh.util.concatenate(bars + caps))
    for gap, holes in ((0.002, 0), (0.3, 1)):
        mesh = frame(gap)
        sil = silhouette.run(mesh, view_along_z(mesh), options=CONTOUR)
        assert int(np.sum(sil.ring_is_hole)) == holes, gap

@pytest.mark.parametrize("method", [CONTOUR, ALPHA])
def test_edge_on_flat_mesh_raises(method: PipelineOptions) -> None:
    square = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], [[0, 1, 2], [0, 2, 3]])
    mesh = make_mesh(square)
    with pytest.raises(DegenerateSilhouette) as err:
        silhouette.run(mesh, view_along_z(mesh), options=method)
    assert err.value.stage == "silhouette"


def test_single_line_raises() -> None:
    line = trimesh.Trimesh([[0, 0, 0], [1, 1, 1], [2, 2, 2]], [[0, 1, 2]], process=False)
    mesh = make_mesh(line)
    with pytest.raises(DegenerateSilhouette):
        silhouette.run(mesh, view_along_z(mesh), options=CONTOUR)


def test_outline_follows_rotation_scale_translation() -> None:
    mesh, _, sil = _sample("humanoid")
    rot = Rotation.from_euler("zyx", [40.0, 75.0, -20.0], degrees=True).as_matrix()
    scale = 0.25
    moved = Mesh(
        vertices=frozen_array(mesh.vertices @ rot.T * scale + 7.0), faces=mesh.faces,
        normals=mesh.normals, uv=None, color=None, component=mesh.component,
        rig_mask=mesh.rig_mask, up=frozen_array(rot @ mesh.up),
    )
    proj = projection.run(moved, options=CONTOUR)
    other = silhouette.run(moved, proj, options=CONTOUR)
    assert abs(other.area / scale**2 - sil.area) < 0.01 * sil.area


def _contour_edges_by_unique(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The contour edges by np.unique over half-edges, each side measured at its own edge."""
    a = faces.ravel()
    b = np.roll(faces, -1, axis=1).ravel()
    c = np.roll(faces, -2, axis=1).ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    e, f = points[hi] - points[lo], points[c] - points[lo]
    side = np.sign(e[:, 0] * f[:, 1] - e[:, 1] * f[:, 0])
    keys, inverse = np.unique(lo * (len(points) + 1) + hi, return_inverse=True)
    pos = np.bincount(inverse, weights=side > 0, minlength=len(keys)) > 0
    neg = np.bincount(inverse, weights=side < 0, minlength=len(keys)) > 0
    keep = ~(pos & neg)
    return np.stack([keys[keep] // (len(points) + 1), keys[keep] % (len(points) + 1)], axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contour_edges_match_a_per_edge_side_test(seed: int) -> None:
    """Contour candidates from the faces' orientation equal those from measuring each
    half-edge's side, on a folded figure (front and back faces, silhouette edges)."""
    mesh = samples.make("humanoid", segments=10).mesh
    rot = Rotation.random(random_state=seed).as_matrix()
    pts = (np.asarray(mesh.vertices) @ rot.T)[:, :2]
    extent = float(np.ptp(pts, axis=0).max())
    faces, area = silhouette._visible_faces(pts, np.asarray(mesh.faces, np.int64), extent)
    got = silhouette._contour_edges(pts, faces, area > 0)
    assert np.array_equal(got, _contour_edges_by_unique(pts, faces))
    assert len(got) < 3 * len(faces) // 2  # interior edges dropped


def test_stable_argsort_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    for n, bound in ((0, 1), (1, 1), (50, 3), (100_000, 20_000)):
        v = rng.integers(0, bound, n)
        assert np.array_equal(silhouette._stable_argsort(v, bound), np.argsort(v, kind="stable"))


@pytest.mark.parametrize("probes", [40, 300])
def test_exhaustive_cover_test_matches_a_test_of_every_face(probes: int) -> None:
    """Both ways (a scan per probe, an R-tree over the faces' boxes) find exactly the probes
    inside some projected face, edges included."""
    mesh = samples.make("humanoid", segments=8).mesh
    pts = (np.asarray(mesh.vertices) @ Rotation.from_euler("xy", [0.3, 0.7]).as_matrix().T)[:, :2]
    faces = np.asarray(mesh.faces, np.int64)
    rng = np.random.default_rng(probes)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    q = np.vstack([lo + rng.random((probes - 10, 2)) * (hi - lo), pts[faces[:10, 0]]])
    tri = pts[faces]
    want = np.array([silhouette._in_triangle(np.broadcast_to(p, (len(tri), 2)), tri).any()
                     for p in q])
    got = silhouette._covered_exhaustive(q, pts, faces)
    assert want.any() and not want.all()
    assert np.array_equal(got, want)
