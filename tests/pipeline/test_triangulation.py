"""Triangulation stage: outline CDT tiles the resampled polygon; classes, neighbours, links."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from autoragdoll.pipeline import mesh_io, projection, samples, silhouette, triangulation
from autoragdoll.pipeline.errors import DegenerateSilhouette
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import ISOLATED, JUNCTION, SLEEVE, TERMINAL, Mesh, Projection, Silhouette
from tests.pipeline.test_silhouette import make_mesh, view_along_z

MODELS = Path(__file__).resolve().parents[2].parent / "shared" / "models"
MODEL_FILES = sorted(
    p.name for p in MODELS.glob("*") if p.suffix in (".obj", ".off", ".ply", ".glb", ".gltf", ".stl")
) if MODELS.is_dir() else []
OPTS = PipelineOptions()


@functools.cache
def _sil(name: str, method: str = "contour") -> Silhouette:
    mesh = samples.to_mesh(samples.make(name))
    proj = projection.run(mesh, options=OPTS)
    return silhouette.run(mesh, proj, options=PipelineOptions.model_validate({"silhouette": method}))


def _signed_areas(tri: triangulation.Triangulation) -> np.ndarray:
    p = tri.points[tri.triangles]
    a, b = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def _resampled(sil: Silhouette, total: int) -> shapely.Geometry:
    """The polygon the stage triangulates, rebuilt from its public resampling helpers."""
    rings = [np.asarray(r) for r in sil.rings]
    counts = triangulation.ring_counts(rings, np.asarray(sil.ring_is_hole), total)
    polys = []
    for k in np.unique(sil.ring_polygon):
        idx = [i for i in np.flatnonzero(sil.ring_polygon == k) if counts[i] > 0]
        shell, holes = idx[0], idx[1:]
        polys.append(shapely.Polygon(triangulation.resample_ring(rings[shell], counts[shell]),
                                     [triangulation.resample_ring(rings[h], counts[h]) for h in holes]))
    return shapely.union_all(polys)


def _check_invariants(tri: triangulation.Triangulation, sil: Silhouette) -> None:
    """Geometry every triangulation must satisfy."""
    t = len(tri.triangles)
    assert np.isfinite(tri.points).all() and tri.triangles.shape == (t, 3)
    assert (_signed_areas(tri) > 0).all()  # counter-clockwise, no degenerate triangle
    # Neighbours are symmetric and share the edge they are across.
    for i in range(3):
        s = tri.neighbors[:, i]
        has = s >= 0
        back = (tri.neighbors[s[has]] == np.flatnonzero(has)[:, None]).any(axis=1)
        assert back.all()
        edge = np.sort(np.stack([tri.triangles[:, i], tri.triangles[:, (i + 1) % 3]], 1), 1)[has]
        other = np.sort(tri.triangles[s[has]], 1)
        assert (np.isin(edge[:, :1], other).ravel() & np.isin(edge[:, 1:], other).ravel()).all()
    np.testing.assert_array_equal(tri.kinds, (tri.neighbors < 0).sum(axis=1))
    assert set(np.unique(tri.kinds)) <= {JUNCTION, SLEEVE, TERMINAL, ISOLATED}
    # Euler: a polygon of p points and h holes triangulates into p - 2 + 2h triangles.
    holes, polys = int(np.sum(sil.ring_is_hole)), len(np.unique(sil.ring_polygon))
    assert t <= len(tri.points) - 2 * polys + 2 * holes
    assert len(tri.point_vertex) == len(tri.points)


@pytest.mark.parametrize("method", ["contour", "alpha"])
@pytest.mark.parametrize("name", samples.NAMES)
def test_triangles_tile_the_resampled_outline(name: str, method: str) -> None:
    sil = _sil(name, method)
    tri = triangulation.run(sil, options=OPTS)
    _check_invariants(tri, sil)
    poly = _resampled(sil, OPTS.outline_points)
    holes = sum(len(p.interiors) for p in shapely.get_parts(poly))
    assert len(tri.triangles) == len(tri.points) - 2 * len(shapely.get_parts(poly)) + 2 * holes
    assert abs(_signed_areas(tri).sum() - poly.area) < 1e-9 * poly.area
    centroids = shapely.points(tri.points[tri.triangles].mean(axis=1))
    assert shapely.within(centroids, poly).all()
    assert abs(poly.area - sil.area) < 0.03 * sil.area  # chords cut little off the outline


@pytest.mark.parametrize("name", ["humanoid", "quadruped"])
def test_covers_silhouette_area_within_one_percent(name: str) -> None:
    sil = _sil(name)
    tri = triangulation.run(sil, options=OPTS)
    assert abs(_signed_areas(tri).sum() - sil.area) < 0.01 * sil.area


def test_t_pose_classes() -> None:
    tri = triangulation.run(_sil("humanoid"), options=OPTS)
    counts = np.bincount(tri.kinds, minlength=4)
    assert counts[TERMINAL] >= 5  # head, two hands, two feet
    assert counts[JUNCTION] >= 3  # neck/shoulders, crotch, armpits
    assert counts[SLEEVE] > counts[JUNCTION] + counts[TERMINAL]


@pytest.mark.parametrize("total", [150, 200, 300])
def test_sample_count_and_uniform_spacing(total: int) -> None:
    sil = _sil("quadruped")
    tri = triangulation.run(sil, options=PipelineOptions(outline_points=total))
    assert abs(len(tri.points) - total) <= max(3, 0.02 * total)
    rings = [np.asarray(r) for r in sil.rings]
    counts = triangulation.ring_counts(rings, np.asarray(sil.ring_is_hole), total)
    ring = tri.points[: counts[0]]  # ring 0 (the exterior) comes first
    arc_step = triangulation._perimeter(rings[0]) / counts[0]
    step = np.linalg.norm(np.roll(ring, -1, axis=0) - ring, axis=1)
    assert step.max() <= arc_step * (1 + 1e-9)  # a chord never beats its arc
    assert np.median(step) > 0.9 * tri.spacing
    assert abs(tri.spacing - arc_step) < 0.02 * arc_step


def test_point_vertex_is_a_nearby_rigged_vertex() -> None:
    mesh = samples.to_mesh(samples.make("humanoid"))
    proj = projection.run(mesh, options=OPTS)
    sil = silhouette.run(mesh, proj, options=OPTS)
    tri = triangulation.run(sil, options=OPTS)
    pts, f = np.asarray(proj.points), np.asarray(mesh.faces)
    longest = np.linalg.norm(pts[f] - pts[np.roll(f, 1, axis=1)], axis=2).max()
    gap = np.linalg.norm(pts[tri.point_vertex] - tri.points, axis=1)
    assert gap.max() <= 0.5 * longest + tri.spacing  # samples lie on (chords of) mesh edges
    assert np.median(gap) < tri.spacing


def test_multipolygon_triangulated_per_polygon() -> None:
    a = trimesh.creation.box(extents=(1.0, 2.0, 1.0))
    b = trimesh.creation.box(extents=(0.5, 0.5, 0.5)).apply_translation((3.0, 0.0, 0.0))
    mesh = make_mesh(trimesh.util.concatenate([a, b]))
    sil = silhouette.run(mesh, view_along_z(mesh), options=OPTS)
    tri = triangulation.run(sil, options=OPTS)
    _check_invariants(tri, sil)
    t = len(tri.triangles)
    rows = np.repeat(np.arange(t), 3)
    ok = tri.neighbors.ravel() >= 0
    graph = coo_matrix((np.ones(ok.sum()), (rows[ok], tri.neighbors.ravel()[ok])), shape=(t, t))
    assert connected_components(graph, directed=False)[0] == 2
    assert abs(_signed_areas(tri).sum() - 2.25) < 0.01 * 2.25  # resampling cuts corners


def test_tiny_hole_dropped_large_hole_kept() -> None:
    rings = [np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float),
             np.array([[2, 2], [2, 6], [6, 6], [6, 2]], float),
             np.array([[8, 8], [8, 8.01], [8.01, 8.01], [8.01, 8]], float)]
    counts = triangulation.ring_counts(rings, np.array([False, True, True]), 100)
    assert counts[2] == 0 and counts[1] >= triangulation.MIN_RING_POINTS
    assert abs(counts.sum() - 100) <= 1


def test_torus_hole_survives() -> None:
    mesh = make_mesh(trimesh.creation.torus(major_radius=1.0, minor_radius=0.25))
    sil = silhouette.run(mesh, view_along_z(mesh), options=OPTS)
    tri = triangulation.run(sil, options=OPTS)
    _check_invariants(tri, sil)
    assert len(tri.triangles) == len(tri.points)  # p - 2 + 2 * 1 hole


def test_empty_silhouette_raises() -> None:
    sil = Silhouette(rings=(), ring_polygon=np.zeros(0, np.int64),
                     ring_is_hole=np.zeros(0, bool), area=0.0, method="contour", alpha=0.0,
                     geometry=shapely.Polygon())
    with pytest.raises(DegenerateSilhouette):
        triangulation.run(sil, options=OPTS)


def _load(name: str) -> Mesh:
    return mesh_io.load_path(MODELS / name, options=OPTS)


@pytest.mark.slow
@pytest.mark.skipif(not MODELS.is_dir(), reason=f"shared models not found at {MODELS}")
@pytest.mark.parametrize("name", MODEL_FILES)
def test_shared_models_outline_stages(name: str) -> None:
    mesh = _load(name)
    proj: Projection = projection.run(mesh, options=OPTS)
    assert proj.area >= (1.0 - projection.SNAP_TOLERANCE) * proj.pca_area
    sil = silhouette.run(mesh, proj, options=OPTS)
    assert sil.area > 0 and sil.geometry.is_valid
    tri = triangulation.run(sil, options=OPTS)
    _check_invariants(tri, sil)
    assert abs(_signed_areas(tri).sum() - sil.area) < 0.05 * sil.area
    rigged = np.flatnonzero(np.asarray(mesh.rig_mask))
    assert np.isin(tri.point_vertex, rigged).all()
