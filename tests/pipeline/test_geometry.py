"""Shared geometry: distances, sampling, the shared ray index on both backends, degenerate
input, and progress from within a stage."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from autoragdoll.pipeline import geometry, samples, skinning
from autoragdoll.pipeline.errors import Canceled, DegenerateMesh
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def figure() -> trimesh.Trimesh:
    return samples.make("humanoid", segments=16).mesh


def test_segment_distances_match_a_dense_search() -> None:
    rng = np.random.default_rng(3)
    pts, a, b = rng.normal(size=(50, 3)), rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    b[2] = a[2]  # a zero-length bone measures to its end
    dist, closest = geometry.segment_distances(pts, a, b)
    t = np.linspace(0.0, 1.0, 20001)
    for s in range(7):
        line = a[s] + t[:, None] * (b[s] - a[s])
        brute = np.linalg.norm(pts[:, None] - line[None], axis=2).min(axis=1)
        assert np.allclose(dist[:, s], brute, atol=1e-3)
    assert np.allclose(dist[:, 2], np.linalg.norm(pts - a[2], axis=1))
    assert np.allclose(np.linalg.norm(pts[:, None] - closest, axis=2), dist)
    assert np.allclose(geometry.segment_distance(pts, a, b), dist)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_row_sums_and_mins_give_numpys_numbers(dtype: type) -> None:
    """Column-at-a-time row sums and minima equal numpy's axis-1 reductions bit for bit
    (magnitudes 1e-9 to 1, so the order of the sums shows), and so do the float32 partial
    sums of the skin weights' export."""
    from autoragdoll.pipeline.export import gltf

    rng = np.random.default_rng(8)
    for k in range(1, 10):
        v = (rng.random((5000, k)) * 10.0 ** rng.integers(-9, 1, (5000, k))).astype(dtype)
        assert np.array_equal(geometry.row_sums(v), v.sum(axis=1))
        v[rng.random(v.shape) < 0.2] = np.inf
        assert np.array_equal(geometry.row_mins(v), v.min(axis=1))
    w = rng.random((5000, 4)).astype(np.float32)
    assert np.array_equal(gltf._partial_sums(w), np.cumsum(w, axis=1, dtype=np.float32))


def test_corner_arrays_give_the_triangles_numbers(figure: trimesh.Trimesh) -> None:
    """Areas, triple products and samples from per-coordinate corners equal those from the
    (m, 3, 3) triangles bit for bit (the triple product as numpy's einsum sums it)."""
    v, f = np.asarray(figure.vertices, np.float64), np.asarray(figure.faces, np.int64)
    tri, corner = v[f], geometry.corners(v, f)
    area = geometry.triangle_areas(tri)
    assert np.array_equal(geometry.corner_areas(corner), area)
    dots = np.einsum("fk,fk->f", tri[:, 0], geometry.cross_rows(tri[:, 1], tri[:, 2]))
    assert np.array_equal(geometry.triple_products(corner), dots)
    for x, y in zip(geometry.sample_corners(corner, area, 5000, np.random.default_rng(3)),
                    geometry.sample_triangles(tri, area, 5000, np.random.default_rng(3)),
                    strict=True):
        assert np.array_equal(x, y)


def test_surface_samples_are_seeded_area_uniform_and_on_their_faces(figure: trimesh.Trimesh) -> None:
    v, f = np.asarray(figure.vertices), np.asarray(figure.faces, np.int64)
    pts, face = geometry.sample_surface(v, f, 20_000, np.random.default_rng(5))
    again, face2 = geometry.sample_surface(v, f, 20_000, np.random.default_rng(5))
    assert np.array_equal(pts, again) and np.array_equal(face, face2)
    tri = v[f[face]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    assert np.abs(np.einsum("ij,ij->i", pts - tri[:, 0], normal)).max() < 1e-9
    area = geometry.triangle_areas(v[f])
    big = area > np.quantile(area, 0.5)  # the larger half of the faces holds its area's share
    assert abs(big[face].mean() - area[big].sum() / area.sum()) < 0.02


def _surfaces(figure: trimesh.Trimesh) -> tuple[geometry.RigSurface, geometry.RigSurface]:
    pytest.importorskip("embreex")
    grid = trimesh.Trimesh(figure.vertices, figure.faces, process=False)
    grid.ray = geometry.GridRays(grid)
    fast = trimesh.Trimesh(figure.vertices, figure.faces, process=False)
    fast.ray = geometry.EmbreeRays(fast)
    size = geometry.model_size(figure.vertices)
    return (geometry.RigSurface(grid, size, "grid"), geometry.RigSurface(fast, size, "embree"))


def _segments(figure: trimesh.Trimesh, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(11)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    start = np.asarray(figure.vertices)[rng.integers(0, len(figure.vertices), n)] + 1e-4 * d
    return start, d, rng.random(n) * 0.6


def test_grid_backend_answers_as_embree(figure: trimesh.Trimesh) -> None:
    grid, fast = _surfaces(figure)
    rng = np.random.default_rng(2)
    lo, hi = figure.bounds
    pts = lo + rng.random((3000, 3)) * (hi - lo)
    inside = fast.contains(pts)
    assert 0.02 < inside.mean() < 0.5
    assert np.array_equal(grid.contains(pts), inside)
    start, d, reach = _segments(figure, 4000)
    blocked = fast.occluded(start, d, reach)
    assert 0.2 < blocked.mean() < 0.9
    assert (grid.occluded(start, d, reach) != blocked).mean() < 0.002  # float32 Embree edges
    origins = np.c_[rng.uniform(lo[0], hi[0], 300), rng.uniform(lo[1], hi[1], 300),
                    np.full(300, lo[2] - 1.0)]
    up = np.tile([0.0, 0.0, 1.0], (300, 1))
    counts = [np.bincount(s.all_hits(origins, up)[0], minlength=300) for s in (grid, fast)]
    assert (counts[0] != counts[1]).mean() < 0.01 and counts[1].sum() > 100
    ray_g, hit_g = grid.first_hits(origins, up)
    ray_f, hit_f = fast.first_hits(origins, up)
    common, ig, jf = np.intersect1d(ray_g, ray_f, return_indices=True)
    assert len(common) >= 0.99 * len(ray_f)
    assert np.abs(hit_g[ig] - hit_f[jf]).max() < 1e-4


def test_embree_rays_answer_as_trimesh_intersector(figure: trimesh.Trimesh) -> None:
    """EmbreeRays gives trimesh's RayMeshIntersector's hits bit for bit (a slanted face
    left degenerate, rays through the whole figure), and its any-hit query agrees."""
    pytest.importorskip("embreex")
    from trimesh.ray import ray_pyembree

    v = np.asarray(figure.vertices, np.float64)
    f = np.asarray(figure.faces, np.int64).copy()
    f[5] = [f[5, 0], f[5, 0], f[5, 1]]  # a face without area: no normal, its hits dropped
    ours = geometry.EmbreeRays(trimesh.Trimesh(v, f, process=False))
    theirs = ray_pyembree.RayMeshIntersector(trimesh.Trimesh(v, f, process=False))
    start, d, reach = _segments(figure, 3000)
    for multiple in (True, False):
        got = ours.intersects_location(start, 3.0 * d, multiple_hits=multiple)
        want = theirs.intersects_location(start, 3.0 * d, multiple_hits=multiple)
        assert len(got[0]) > 1000
        for x, y in zip(got, want, strict=True):
            assert x.dtype.kind == y.dtype.kind and np.array_equal(x, y)
    wrap = theirs._scene
    want = wrap.run(start, d, dists=np.asarray(reach * wrap.scale, np.float32), query="OCCLUDED")
    assert np.array_equal(ours.occluded(start, d, reach), np.asarray(want) >= 0)
    assert np.array_equal(ours.face_normals(), theirs.mesh.face_normals)
    some = np.random.default_rng(1).integers(0, len(f), 777)
    assert np.array_equal(ours.face_normals(some), theirs.mesh.face_normals[some])
    assert not ours.face_normals()[5].any()
    assert all(np.array_equal(x, y) for x, y in zip(ours.bounds(), theirs.mesh.bounds, strict=True))


def test_grid_answers_do_not_depend_on_batch_size(figure: trimesh.Trimesh,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    grid = geometry.GridRays(trimesh.Trimesh(figure.vertices, figure.faces, process=False))
    start, d, reach = _segments(figure, 1500)
    whole = grid.occluded(start, d, reach)
    hits = grid.intersects_location(start, d, multiple_hits=True)
    monkeypatch.setattr(geometry, "GRID_STEP_BUDGET", 37)
    monkeypatch.setattr(geometry, "GRID_PAIR_BUDGET", 101)
    assert np.array_equal(grid.occluded(start, d, reach), whole)
    small = grid.intersects_location(start, d, multiple_hits=True)
    assert all(np.array_equal(x, y) for x, y in zip(hits, small, strict=True))


def test_nearest_first_visibility_gives_the_full_tests_heat(figure: trimesh.Trimesh) -> None:
    _, fast = _surfaces(figure)
    v = np.asarray(figure.vertices)
    rng = np.random.default_rng(4)
    a = v.mean(axis=0) + rng.normal(scale=0.2, size=(9, 3))
    b = a + rng.normal(scale=0.3, size=(9, 3))
    ids, dist, along = skinning._nearest_bones(v, a, b, 4)
    eps, dmin = 1e-4, 1e-5
    near = skinning._closest(a, b, ids.ravel(), along.ravel())
    full = skinning._visible(fast, np.repeat(v, 4, axis=0), near, eps).reshape(-1, 4)
    lazy = skinning._visibility(fast, v, dist, ids, along, a, b, eps, dmin)
    driver = np.arange(9) % 5
    for x, y in zip(skinning._heat_sources(dist, ids, full, driver, 5, dmin),
                    skinning._heat_sources(dist, ids, lazy, driver, 5, dmin), strict=True):
        assert np.array_equal(x, y)
    assert full.any(axis=1).tolist() == lazy.any(axis=1).tolist()


def test_pipeline_without_embree_warns_once_and_rigs_alike(tmp_path: Path) -> None:
    """A child process whose ``import embreex`` fails runs the grid backend end to end."""
    pytest.importorskip("embreex")
    sample = samples.make("humanoid", segments=14).mesh
    path = tmp_path / "h.glb"
    path.write_bytes(sample.export(file_type="glb"))
    code = (
        "import sys, json; sys.modules['embreex'] = None\n"
        "import logging; logging.basicConfig(level=logging.WARNING)\n"
        "from pathlib import Path\n"
        "from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline\n"
        "from autoragdoll.pipeline.options import PipelineOptions\n"
        f"data = Path({str(path)!r}).read_bytes()\n"
        "r = run_pipeline(MeshSource(data, 'glb'), PipelineOptions())\n"
        "r = run_pipeline(MeshSource(data, 'glb'), PipelineOptions())\n"
        "print(json.dumps({'pos': r.skeleton.positions.tolist(), 'w': r.skin.weights.tolist(),"
        " 'j': r.skin.joints.tolist()}))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True, timeout=300)
    assert out.stderr.count("embreex is not installed") == 1, out.stderr
    slow = json.loads(out.stdout.strip().splitlines()[-1])
    fast = run_pipeline(MeshSource(path.read_bytes(), "glb"), PipelineOptions())
    assert np.allclose(slow["pos"], fast.skeleton.positions, atol=1e-6)
    same = np.all(np.asarray(slow["j"]) == fast.skin.joints, axis=1)
    assert same.mean() > 0.99
    assert np.abs(np.asarray(slow["w"])[same] - fast.skin.weights[same]).max() < 0.05


def _ply(m: trimesh.Trimesh) -> MeshSource:
    return MeshSource(m.export(file_type="ply"), "ply")


@pytest.mark.parametrize("name", ["triangle", "plane", "flat_figure"])
def test_flat_meshes_fail_with_degenerate_mesh_and_no_runtime_warning(name: str) -> None:
    if name == "triangle":
        m = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    elif name == "plane":
        m = trimesh.creation.box().slice_plane([0, 0, 0.5], [0, 0, -1], cap=False)
        m = trimesh.Trimesh(m.vertices, m.faces[np.abs(m.face_normals[:, 2]) > 0.99])
    else:
        m = samples.make("humanoid", segments=10).mesh.copy()
        m.vertices[:, 2] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.raises(DegenerateMesh) as err:
            run_pipeline(_ply(m), PipelineOptions())
    assert err.value.code == "degenerate-mesh" and err.value.stage == "projection"


def test_a_thin_but_solid_board_is_rigged() -> None:
    board = trimesh.creation.box(extents=[0.3, 1.8, 0.01])  # 0.56% of its length thick
    result = run_pipeline(_ply(board), PipelineOptions())
    assert len(result.skeleton.names) >= 2


def test_long_stages_report_fractions_and_can_be_stopped_inside() -> None:
    calls: list[tuple] = []
    source = _ply(samples.make("humanoid", segments=12).mesh)
    run_pipeline(source, PipelineOptions(), progress=lambda *a: calls.append(a))
    inside = [c[3] for c in calls if len(c) == 4 and c[0] == "skinning"]
    assert len(inside) >= 3 and inside == sorted(inside) and inside[-1] == 1.0
    assert all(0.0 <= f <= 1.0 for f in inside)
    boundary = [c for c in calls if len(c) == 3]
    assert [c[1] for c in boundary] == sorted(c[1] for c in boundary)

    def stop(stage: str, index: int, total: int, fraction: float = 0.0) -> None:
        if stage == "skinning" and fraction > 0.0:
            raise Canceled("stop", stage=stage)

    with pytest.raises(Canceled):
        run_pipeline(source, PipelineOptions(), progress=stop)


def test_grid_stays_bounded_for_long_slanted_slivers() -> None:
    """Thin triangles across the whole box would each cover a cube of cells: the grid
    coarsens instead, and still answers exactly."""
    rng = np.random.default_rng(8)
    a = rng.random((400, 3))
    b = 1.0 - a
    c = a + 1e-3 * rng.normal(size=(400, 3))
    v = np.concatenate([a, b, c])
    f = np.arange(1200).reshape(3, -1).T
    grid = geometry.GridRays(trimesh.Trimesh(v, f, process=False))
    assert len(grid._items) <= geometry.GRID_BIN_BUDGET_PER_FACE * 400 + geometry.GRID_BIN_SLACK
    o = rng.random((200, 3)) * 0.2
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    brute = np.zeros(200, bool)
    for i in range(200):
        t, ok = grid._intersect(np.repeat(o[i:i + 1], 400, 0), np.repeat(d[i:i + 1], 400, 0),
                                np.arange(400))
        brute[i] = bool((ok & (t <= 2.0)).any())
    assert np.array_equal(grid.occluded(o, d, np.full(200, 2.0)), brute)


def test_closest_point_matches_trimesh() -> None:
    """The R-tree-free closest point finds trimesh's distances and points; of equally near
    faces it takes the one facing the point."""
    from autoragdoll.pipeline import samples
    from autoragdoll.pipeline.geometry import closest_point

    tm = samples.make("humanoid", segments=12).mesh
    rng = np.random.default_rng(3)
    lo, hi = tm.bounds
    pts = np.vstack([lo + (hi - lo) * rng.random((30, 3)),
                     tm.vertices[rng.integers(0, len(tm.vertices), 20)] * 1.02])
    ref, ref_d, _ = trimesh.proximity.closest_point(tm, pts)
    got, got_d, tri = closest_point(tm, pts)
    np.testing.assert_allclose(got_d, ref_d, atol=1e-6)
    same = np.linalg.norm(got - ref, axis=1) < 1e-9  # equally near faces may meet apart
    assert same.mean() > 0.9
    close = trimesh.triangles.closest_point(tm.triangles[tri], pts)
    np.testing.assert_allclose(close, got, atol=1e-12)
    facing = np.einsum("ij,ij->i", tm.face_normals[tri], pts - got)
    outside = ~tm.contains(pts)
    assert outside.sum() > 10
    assert (facing[outside] >= -1e-9).all(), "outside points get a face that looks at them"


def test_contains_matches_trimesh_on_closed_meshes() -> None:
    """Parity along fixed directions gives trimesh's contains_points answer on a closed
    figure, on both backends."""
    closed = samples.make("humanoid", segments=12).mesh
    rng = np.random.default_rng(3)
    lo, hi = closed.bounds
    pts = lo + rng.random((400, 3)) * (hi - lo)
    for surface in _surfaces(closed):
        assert np.array_equal(surface.contains(pts), closed.contains(pts))


def test_column_helpers_give_numpys_own_numbers() -> None:
    """bounds/extent/row_norms/rows_all/all_marked/column_means: bit-identical to the numpy
    reductions they stand for, on rows whose sums depend on the summation order."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 1000, 100_003):
        v = (rng.standard_normal((n, 3)) * 10.0 ** rng.integers(-8, 8, (n, 3)))
        lo, hi = geometry.bounds(v)
        assert np.array_equal(lo, v.min(axis=0)) and np.array_equal(hi, v.max(axis=0))
        assert np.array_equal(geometry.extent(v), np.ptp(v, axis=0))
        assert np.array_equal(geometry.row_norms(v), np.linalg.norm(v, axis=1))
        assert np.array_equal(geometry.column_means(v), v.mean(axis=0))
        b = v > 0
        assert np.array_equal(geometry.rows_all(b), b.all(axis=1))
        faces = rng.integers(0, n, (2 * n, 3))
        assert np.array_equal(geometry.all_marked(b[:, 0], faces), b[:, 0][faces].all(axis=1))
    assert np.array_equal(geometry.bounds(np.ones((3, 2), np.float32))[0], np.ones(2, np.float32))
