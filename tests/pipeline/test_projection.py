"""Projection stage: largest-area view, basis conventions, rig mask, invariance."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import geometry, projection, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Mesh, Projection, frozen_array

OPTS = PipelineOptions()
X, Y, Z = np.eye(3)
# A view whose in-plane point spread is this isotropic (smaller over larger principal
# variance) fixes no in-plane axes: only its view direction is compared.
ISOTROPIC_SPREAD = 0.9


@functools.cache
def _mesh(name: str) -> Mesh:
    return samples.to_mesh(samples.make(name))


@functools.cache
def _proj(name: str) -> Projection:
    return projection.run(_mesh(name), options=OPTS)


def _transformed(mesh: Mesh, rot: np.ndarray, scale: float, shift: np.ndarray) -> Mesh:
    return Mesh(
        vertices=frozen_array(mesh.vertices @ rot.T * scale + shift),
        faces=mesh.faces, normals=frozen_array(mesh.normals @ rot.T), uv=None, color=None,
        component=mesh.component, rig_mask=mesh.rig_mask, up=frozen_array(rot @ mesh.up),
    )


def _cos_deg(deg: float) -> float:
    return float(np.cos(np.deg2rad(deg)))


def test_humanoid_seen_from_the_front() -> None:
    d = _proj("humanoid").basis[2]
    assert d @ Z > _cos_deg(3.0), d  # the sample faces +Z: seen from the front, not the back


def test_quadruped_seen_from_the_side_with_body_in_plane() -> None:
    p = _proj("quadruped")
    d = p.basis[2]
    # Side view: horizontal, mostly along Z; the leg pairs separating makes a ~20 degree yaw
    # larger still, so the body axis X stays mostly in the image plane.
    assert abs(d @ Y) < np.sin(np.deg2rad(5.0))
    assert abs(d @ Z) > _cos_deg(35.0)
    assert abs(p.basis[0] @ X) > _cos_deg(35.0)
    assert p.area > 1.05 * p.pca_area  # the search beats the PCA guess clearly


def test_octopus_seen_from_above() -> None:
    d = _proj("octopus").basis[2]
    assert d @ Y > _cos_deg(3.0)


@pytest.mark.parametrize("name", samples.NAMES)
def test_area_at_least_pca_and_more_than_other_axes(name: str) -> None:
    p = _proj(name)
    # snapping to an exactly upright view may give up SNAP_TOLERANCE of the area
    assert p.area >= (1.0 - projection.SNAP_TOLERANCE) * p.pca_area > 0
    assert p.candidates_tried > 100
    grid = projection._Raster(_samples(name), projection.GRID_CELLS, np.eye(3))
    others = grid.areas(np.eye(3))
    assert p.area >= (1.0 - projection.SNAP_TOLERANCE) * others.max()


def _samples(name: str) -> np.ndarray:
    mesh = _mesh(name)
    return projection.surface_samples(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                                      30_000, np.random.default_rng(OPTS.seed))


@pytest.mark.parametrize("name", samples.NAMES)
def test_basis_right_handed_and_points_consistent(name: str) -> None:
    p, mesh = _proj(name), _mesh(name)
    b = p.basis
    np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.cross(b[0], b[1]), b[2], atol=1e-12)
    np.testing.assert_allclose(p.points, mesh.vertices @ b[:2].T, atol=1e-12)
    np.testing.assert_allclose(p.depth, mesh.vertices @ b[2], atol=1e-12)
    assert not p.points.flags.writeable


@pytest.mark.parametrize("name", ["humanoid", "quadruped"])
def test_v_is_projected_up(name: str) -> None:
    b = _proj(name).basis
    up_in_plane = Y - (Y @ b[2]) * b[2]
    np.testing.assert_allclose(b[1], up_in_plane / np.linalg.norm(up_in_plane), atol=1e-12)


def test_without_search_uses_pca_least_variance() -> None:
    mesh = _mesh("quadruped")
    p = projection.run(mesh, options=PipelineOptions(view_search=False))
    centres, w = projection._centres(geometry.corners(np.asarray(mesh.vertices),
                                                      np.asarray(mesh.faces)))
    least, _ = projection._pca(centres, w)
    assert abs(p.basis[2] @ least) > 1 - 1e-9
    assert p.area == p.pca_area and p.candidates_tried == 1


def test_deterministic() -> None:
    mesh = _mesh("quadruped")
    a, b = projection.run(mesh, options=OPTS), projection.run(mesh, options=OPTS)
    np.testing.assert_array_equal(a.basis, b.basis)
    assert a.area == b.area


@pytest.mark.parametrize("name", samples.NAMES)
def test_rotation_scale_translation_invariance(name: str) -> None:
    rot = Rotation.from_euler("xyz", [31.0, -47.0, 112.0], degrees=True).as_matrix()
    scale, shift = 3.7, np.array([5.0, -2.0, 11.0])
    p = _proj(name)
    q = projection.run(_transformed(_mesh(name), rot, scale, shift), options=OPTS)
    assert abs(q.basis[2] @ (rot @ p.basis[2])) > _cos_deg(2.0)
    np.testing.assert_allclose(q.area / p.area, scale**2, rtol=0.03)
    spread = np.linalg.eigvalsh(np.cov((p.points - p.points.mean(0)).T))
    if spread[0] < ISOTROPIC_SPREAD * spread[1]:  # else the in-plane axes are free (radial figure)
        np.testing.assert_allclose(q.basis, p.basis @ rot.T, atol=0.04)
        a = p.points - p.points.mean(0)
        b = (q.points - q.points.mean(0)) / scale
        assert np.abs(a - b).max() < 0.05 * np.abs(a).max()


def test_only_rigged_faces_choose_the_view() -> None:
    body = _mesh("humanoid")
    # An unrigged thin plate lying in the XZ plane, far larger than the figure from above.
    plate = trimesh.creation.box(extents=(6.0, 0.01, 6.0))
    v = np.vstack([body.vertices, plate.vertices])
    f = np.vstack([body.faces, plate.faces + len(body.vertices)])
    rig = np.r_[np.ones(len(body.vertices), bool), np.zeros(len(plate.vertices), bool)]
    mesh = Mesh(vertices=frozen_array(v), faces=frozen_array(f, np.int64),
                normals=frozen_array(np.zeros_like(v)), uv=None, color=None,
                component=frozen_array(rig.astype(np.int64) * 0), rig_mask=frozen_array(rig),
                up=frozen_array(Y))
    p = projection.run(mesh, options=OPTS)
    assert abs(p.basis[2] @ Z) > _cos_deg(3.0)
    assert p.points.shape == (len(v), 2) and p.depth.shape == (len(v),)


@pytest.mark.parametrize("turn_deg", [5.0, 9.0, 15.0])
def test_a_standing_figure_seen_a_few_degrees_off_its_front_gets_the_front_view(
        turn_deg: float) -> None:
    """Near-tied areas can leave the chosen view some degrees off a symmetric figure's
    front, where its legs no longer stand apart cleanly; the second look is the exact front
    view (along the thinnest horizontal direction) even for a small turn."""
    mesh = samples.to_mesh(samples.make("humanoid"))
    front = projection.run(mesh, options=PipelineOptions())
    rot = Rotation.from_rotvec(np.deg2rad(turn_deg) * np.asarray(mesh.up)).as_matrix()
    basis = front.basis @ rot.T
    v = np.asarray(mesh.vertices)
    turned = Projection(basis=frozen_array(basis), points=frozen_array(v @ basis[:2].T),
                        depth=frozen_array(v @ basis[2]), area=front.area,
                        pca_area=front.pca_area)
    second = projection.front_view(mesh, turned, options=PipelineOptions())
    assert second is not None
    assert abs(float(second.basis[2] @ front.basis[2])) > _cos_deg(1.0)
    assert projection.front_view(mesh, front, options=PipelineOptions()) is None


@pytest.mark.parametrize("turn_deg", [3.0, 6.0, 9.0])
def test_a_long_body_seen_a_few_degrees_off_its_side_gets_the_side_view(turn_deg: float) -> None:
    """A four-legged body seen some degrees off its side gets the exact side view (along its
    thinnest horizontal direction, +-Z for the sample), from either side; a view already
    there, one far off it (40 degrees), one whose area the side view would cut by more than
    a tenth (the sample's legs part at 12 degrees) and a standing figure get no second look."""
    mesh = samples.to_mesh(samples.make("quadruped"))

    def seen(deg: float, body: Mesh = mesh) -> Projection:
        d = Rotation.from_rotvec(np.deg2rad(deg) * Y).as_matrix() @ Z
        basis = np.stack([np.cross(Y, d), Y, d])
        v = np.asarray(body.vertices)
        return Projection(basis=frozen_array(basis), points=frozen_array(v @ basis[:2].T),
                          depth=frozen_array(v @ basis[2]), area=1.0, pca_area=1.0)

    for sign in (1.0, -1.0):
        side = projection.side_view(mesh, seen(sign * turn_deg), options=PipelineOptions())
        assert side is not None
        assert abs(float(side.basis[2] @ Z)) > _cos_deg(1.0)
    assert projection.side_view(mesh, seen(0.5), options=PipelineOptions()) is None
    assert projection.side_view(mesh, seen(40.0), options=PipelineOptions()) is None
    assert projection.side_view(mesh, seen(12.0), options=PipelineOptions()) is None
    standing = samples.to_mesh(samples.make("humanoid"))
    assert projection.side_view(standing, projection.run(standing, options=OPTS),
                                options=PipelineOptions()) is None
    # a long body on one base (a cup, a teapot, a brick) stands on no separate feet
    brick = trimesh.creation.box(extents=(1.94, 1.45, 0.47))
    bv = np.asarray(brick.vertices)
    on_base = Mesh(vertices=frozen_array(bv), faces=frozen_array(brick.faces, np.int64),
                   normals=frozen_array(np.zeros_like(bv)), uv=None, color=None,
                   component=frozen_array(np.zeros(len(bv), np.int64)),
                   rig_mask=frozen_array(np.ones(len(bv), bool)), up=frozen_array(Y))
    assert projection.side_view(on_base, seen(6.0, on_base), options=PipelineOptions()) is None


def _raster(mesh: Mesh) -> tuple[projection._Raster, np.ndarray]:
    verts, faces = projection.rigged_faces(mesh)
    corner = geometry.corners(verts, faces)
    centres, weights = projection._centres(corner)
    pts = projection._surface_samples(corner, weights, projection._diameter(centres),
                                      np.random.default_rng(OPTS.seed))
    frame = projection._mesh_frame(projection._pca(centres, weights)[1], np.asarray(mesh.up), pts)
    return projection._Raster(pts, projection.GRID_CELLS, frame), pts


@pytest.mark.parametrize("turn_deg", [-12.0, -4.0, 4.0, 12.0])
def test_an_upright_view_a_few_degrees_off_a_figures_front_is_squared_up(turn_deg: float) -> None:
    """The T-posed sample stands on two feet with its arms across: an upright view turned
    up to SQUARE_ANGLE off its front is turned onto the front, from either side; one turned
    30 degrees, or tilted off upright, is left as it is."""
    mesh = _mesh("humanoid")
    grid, pts = _raster(mesh)
    up = np.asarray(mesh.up, np.float64)

    def turned(deg: float) -> np.ndarray:
        return Rotation.from_rotvec(np.deg2rad(deg) * up).as_matrix() @ Z

    def square(d: np.ndarray) -> tuple[np.ndarray, float, int]:
        return projection._square_up(grid, d, float(grid.areas(d[None])[0]), up, pts)

    d, _, tried = square(turned(turn_deg))
    assert tried == 1 and abs(float(d @ Z)) > _cos_deg(0.5)
    assert np.allclose(square(turned(30.0))[0], turned(30.0))
    tilted = projection._unit(turned(turn_deg) + 0.2 * up)
    assert np.allclose(square(tilted)[0], tilted)


def test_a_cup_on_one_base_is_not_squared_up() -> None:
    cup = trimesh.creation.cylinder(radius=0.4, height=1.0, sections=48)
    cup.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, X))  # axis along Y
    handle = trimesh.creation.box(extents=(0.5, 0.3, 0.1))
    handle.apply_translation((0.55, 0.0, 0.0))
    body = trimesh.util.concatenate([cup, handle])
    v = np.asarray(body.vertices)
    mesh = Mesh(vertices=frozen_array(v), faces=frozen_array(body.faces, np.int64),
                normals=frozen_array(np.zeros_like(v)), uv=None, color=None,
                component=frozen_array(np.zeros(len(v), np.int64)),
                rig_mask=frozen_array(np.ones(len(v), bool)), up=frozen_array(Y))
    grid, pts = _raster(mesh)
    d = Rotation.from_rotvec(np.deg2rad(5.0) * Y).as_matrix() @ Z
    out, _, tried = projection._square_up(grid, d, float(grid.areas(d[None])[0]), Y, pts)
    assert out is d and tried == 0


@pytest.mark.parametrize("name", ["armadillo.obj", "sinbad.glb"])
def test_a_real_figure_gets_one_view_whatever_its_tessellation(name: str,
                                                               shared_models: Path) -> None:
    """Each triangle split in four (the same surface): the mirrored near-best views either
    side of the front used to flip with it (armadillo 12 degrees, sinbad 13)."""
    from autoragdoll.pipeline import mesh_io

    path = shared_models / name
    coarse = mesh_io.load_mesh(path.read_bytes(), file_type=path.suffix[1:], options=OPTS)
    fine_tm = trimesh.Trimesh(np.asarray(coarse.vertices), np.asarray(coarse.faces),
                              process=False).subdivide()
    fine = mesh_io.load_mesh(fine_tm.export(file_type="glb"), file_type="glb", options=OPTS)
    a, b = (projection.run(m, options=OPTS).basis[2] for m in (coarse, fine))
    assert abs(float(a @ b)) > _cos_deg(1.0)
