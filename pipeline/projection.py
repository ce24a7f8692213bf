"""Projection stage: the view direction with the largest projected area.

The first guess is the direction of least variance of the area-weighted triangle centres
(PCA). With ``options.view_search`` a deterministic search over a Fibonacci hemisphere,
followed by local refinement, maximises the projected area estimated by rasterising area-
uniform surface samples on an occupancy grid of fixed cell size. All search directions
live in a frame built from the mesh itself (up axis, PCA, skewness), so a rotated, scaled
or translated mesh gets the corresponding view.

Two second looks, run by the orchestrator after the chordal axis: :func:`front_view` (a
standing figure not seen as a biped, from its thinnest horizontal direction: its front) and
:func:`side_view` (a body longer than tall seen nearly from its side, from exactly its side).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from autoragdoll.pipeline import geometry
from autoragdoll.pipeline.errors import DegenerateMesh, EmptyMesh
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Mesh, Projection, frozen_array

F64 = NDArray[np.float64]

GRID_CELLS = 128  # occupancy-grid cells across the bounding-sphere diameter
COARSE_CELLS = 64  # grid of the hemisphere sweep
COARSE_SHARE = 0.25  # share of the samples the hemisphere sweep uses
SAMPLES_PER_CELL = 3.0  # surface samples per grid cell of surface area
MIN_SAMPLES, MAX_SAMPLES = 10_000, 40_000
HEMISPHERE_CANDIDATES = 128
REFINE_ROUNDS = 4
REFINE_RING = 8  # directions per refinement ring around the current best
REFINE_START = 0.12  # radians, first refinement radius (about the hemisphere spacing)
SEARCH_GAIN_MIN = 0.02  # relative score gain the search needs to replace the PCA guess
UP_PENALTY = 0.02  # relative area given up by a top view, to prefer upright views on ties
# An upright (or exact top) view makes the biped reasoning and joint names work; a big-headed
# figure (robot_expressive) seen 30 degrees from above has 8% more area, so a snap may trade
# up to 10% of the area for an upright view within 35 degrees.
UPRIGHT_SNAP_ANGLE = np.deg2rad(35.0)  # try snapping to exactly upright / top within this
SNAP_TOLERANCE = 0.10  # accept a snapped view losing at most this share of area
SQUARE_ANGLE = np.deg2rad(15.0)  # an upright view this near a principal direction turns onto it...
SQUARE_TOLERANCE = 0.03  # ...if it loses at most this share of the area
SQUARE_SAME_COS = np.cos(np.deg2rad(0.1))  # ...and is not already on it
SQUARE_DISTINCT = 0.8  # horizontal spreads nearer than this ratio give no principal direction
TOP_VIEW_COS = np.cos(np.deg2rad(45.0))  # |d.up| above this: seen from above
SKEW_MIN = 0.05  # standardised third moment below this: no preferred side
PARALLEL_EPS = 1e-9
TINY_AREA = 1e-300
DIRECTION_CHUNK = 32  # directions rasterised per batch (bounds memory)
UPRIGHT_COS = 0.3  # front_view: only for views within ~73 degrees of horizontal
FRONT_UPRIGHT = 0.8  # front_view: a standing figure is at least this tall against its length
FRONT_SAME_COS = 0.9994  # front_view: a view within 2 degrees of the current one is the same
SIDE_LONG = 1.0  # side_view: a body at least this many times longer than tall...
SIDE_SNAP_ANGLE = np.deg2rad(25.0)  # ...seen within this of its side is seen exactly from it
FEET_ZONE = 0.05  # side_view: surface this low (share of the height) is where a body stands
FEET_CELLS = 48  # ...rasterised on this many cells across its longest horizontal extent


def run(mesh: Mesh, *, options: PipelineOptions) -> Projection:
    """Project every vertex onto the plane of the largest-area view of the rigged part."""
    verts, faces = rigged_faces(mesh)
    corner = geometry.corners(verts, faces)
    _refuse_degenerate(mesh, verts, faces, corner)
    up = _unit(np.asarray(mesh.up, np.float64))
    centres, weights = _centres(corner)
    pca_dir, pca_axes = _pca(centres, weights)
    rng = np.random.default_rng(options.seed)
    pts = _surface_samples(corner, weights, _diameter(centres), rng)
    frame = _mesh_frame(pca_axes, up, pts)
    grid = _Raster(pts, GRID_CELLS, frame)
    pca_area = float(grid.areas(pca_dir[None])[0])
    if options.view_search:
        d, area, tried = _search(grid, pca_axes, up, frame, pca_area, pts)
    else:
        d, area, tried = pca_dir, pca_area, 1
    basis = _basis(_orient(d, up, pts), up, pts)
    v = np.asarray(mesh.vertices, np.float64)
    return Projection(
        basis=frozen_array(basis, np.float64),
        points=frozen_array(v @ basis[:2].T, np.float64),
        depth=frozen_array(v @ basis[2], np.float64),
        area=float(area),
        pca_area=pca_area,
        candidates_tried=int(tried),
    )


@dataclass(frozen=True, slots=True)
class _Footprint:
    """Surface samples of the rigged part and their horizontal principal directions.

    pts, flat : (s, 3) float64 samples, and the same flattened onto the ground and centred
    up, thin, long : (3,) float64 unit up; the thinnest and the longest horizontal direction
    centres, weights : (m, 3) face centres and (m,) areas of the rigged faces
    """

    pts: F64
    flat: F64
    up: F64
    thin: F64
    long: F64
    centres: F64
    weights: F64


def _footprint(mesh: Mesh, current: Projection, options: PipelineOptions) -> _Footprint | None:
    """The samples behind a second look; None when ``current`` is not a view from the side
    (within UPRIGHT_COS of horizontal) or the samples have no two horizontal directions."""
    verts, faces = rigged_faces(mesh)
    up = _unit(np.asarray(mesh.up, np.float64))
    if abs(float(current.basis[2] @ up)) > 1.0 - UPRIGHT_COS or len(faces) == 0:
        return None
    corner = geometry.corners(verts, faces)
    centres, weights = _centres(corner)
    pts = _surface_samples(corner, weights, _diameter(centres), np.random.default_rng(options.seed))
    flat = pts - np.outer(pts @ up, up)
    flat = flat - flat.mean(axis=0)
    _, vecs = np.linalg.eigh(flat.T @ flat)
    horizontal = [vecs[:, k] for k in range(3) if abs(float(vecs[:, k] @ up)) < 0.5]
    if len(horizontal) < 2:
        return None
    return _Footprint(pts, flat, up, horizontal[0], horizontal[-1], centres, weights)


def _seen_along(mesh: Mesh, current: Projection, d: F64, fp: _Footprint, area: float,
                extra: int) -> Projection:
    """``mesh`` projected along ``d`` (a second look after ``current``)."""
    basis = _basis(_orient(d, fp.up, fp.pts), fp.up, fp.pts)
    v = np.asarray(mesh.vertices, np.float64)
    return Projection(
        basis=frozen_array(basis, np.float64),
        points=frozen_array(v @ basis[:2].T, np.float64),
        depth=frozen_array(v @ basis[2], np.float64),
        area=area, pca_area=current.pca_area, candidates_tried=current.candidates_tried + extra,
    )


def front_view(mesh: Mesh, current: Projection, *, options: PipelineOptions) -> Projection | None:
    """The view along a standing figure's thinnest horizontal direction (a biped's front
    view: its legs stand apart), or None when the figure does not stand taller than
    FRONT_UPRIGHT x its length, is not seen from the side, or is already seen this way."""
    fp = _footprint(mesh, current, options)
    if fp is None:
        return None
    height = float(np.ptp(fp.pts @ fp.up))
    if height < FRONT_UPRIGHT * float(np.ptp(fp.flat @ fp.long)):
        return None
    return _thin_view(mesh, current, fp)


def thin_view(mesh: Mesh, current: Projection, *, options: PipelineOptions) -> Projection | None:
    """The view along the rigged surface's thinnest horizontal direction (a standing
    figure's front, a four-legged animal's side), or None when ``current`` is not seen from
    the side or already sees it this way."""
    fp = _footprint(mesh, current, options)
    return None if fp is None else _thin_view(mesh, current, fp)


def _thin_view(mesh: Mesh, current: Projection, fp: _Footprint) -> Projection | None:
    """``mesh`` seen along ``fp``'s thinnest horizontal direction, unless ``current`` is."""
    if abs(float(fp.thin @ current.basis[2])) > FRONT_SAME_COS:
        return None
    return _seen_along(mesh, current, _unit(fp.thin), fp, current.area, 1)


def side_view(mesh: Mesh, current: Projection, *, options: PipelineOptions) -> Projection | None:
    """The view along the thinnest horizontal direction of a body longer than tall that is
    seen within SIDE_SNAP_ANGLE of it (and not within 2 degrees), if it loses at most
    SNAP_TOLERANCE of the area; else None. Near-tied areas leave the search up to 20 degrees
    off a four-legged animal's side, and where it lands decides whether the near and far
    legs overlap (and the lifting splits them) or half part (and the axis loses feet)."""
    fp = _footprint(mesh, current, options)
    if fp is None:
        return None
    if float(np.ptp(fp.flat @ fp.long)) < SIDE_LONG * float(np.ptp(fp.pts @ fp.up)):
        return None
    if _feet(fp.flat @ np.stack([fp.long, fp.thin]).T, fp.pts @ fp.up) < 2:  # a cup, a teapot
        return None
    d = np.asarray(current.basis[2], np.float64)
    c = float(fp.thin @ d)
    if abs(c) < np.cos(SIDE_SNAP_ANGLE) or abs(c) > FRONT_SAME_COS:
        return None
    target = _unit(fp.thin - float(fp.thin @ fp.up) * fp.up) * np.sign(c)
    grid = _Raster(fp.pts, GRID_CELLS, _mesh_frame(_pca(fp.centres, fp.weights)[1], fp.up, fp.pts))
    now, snapped = (float(a) for a in grid.areas(np.stack([d, target])))
    if snapped < (1.0 - SNAP_TOLERANCE) * now:
        return None
    return _seen_along(mesh, current, target, fp, current.area * snapped / max(now, TINY_AREA), 2)


def _feet(ground_xy: F64, heights: F64) -> int:
    """Separate patches on which the samples stand: the connected components (8-neighbour)
    of the FEET_CELLS grid cells holding the samples within FEET_ZONE of the lowest."""
    low = heights <= heights.min() + FEET_ZONE * max(float(np.ptp(heights)), TINY_AREA)
    xy = ground_xy[low]
    cell = max(float(np.ptp(ground_xy, axis=0).max()), TINY_AREA) / FEET_CELLS
    ij = np.floor((xy - ground_xy.min(axis=0)) / cell).astype(np.int64)
    grid = np.zeros(tuple(ij.max(axis=0) + 1), bool)
    grid[ij[:, 0], ij[:, 1]] = True
    _, count = ndimage.label(grid, structure=np.ones((3, 3), bool))
    return int(count)


def rigged_faces(mesh: Mesh) -> tuple[F64, NDArray[np.int64]]:
    """Vertices (n, 3) and the faces (m, 3) whose three vertices are all rigged.

    Falls back to every face when no face is fully rigged.
    """
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    if len(f) == 0 or len(v) == 0:
        raise EmptyMesh(f"got {len(v)} vertices and {len(f)} faces", stage="projection")
    rigged = geometry.rigged_faces(mesh)
    return v, (rigged if len(rigged) else f)


def _refuse_degenerate(mesh: Mesh, verts: F64, faces: NDArray[np.int64],
                       corner: list[list[F64]]) -> None:
    """Raise DegenerateMesh for a flat rigged part, or a closed one of no volume: it has no
    body to rig, and its masses would be arbitrary. ``corner`` is the faces' corners
    (:func:`geometry.corners`)."""
    ids = used_vertices(faces, len(verts))
    used = verts if len(ids) == len(verts) else verts[ids]
    share = geometry.thickness_share(used)
    if share < geometry.FLAT_SHARE:
        raise DegenerateMesh(
            f"the mesh is flat: {share:.2g} of its length thick (at least "
            f"{geometry.FLAT_SHARE:g} is needed for a body with volume)", stage="projection")
    volume = abs(float(geometry.triple_products(corner).sum())) / 6
    box = float(np.prod(geometry.extent(used)))
    if mesh.watertight and volume <= geometry.FLAT_SHARE * box * geometry.FLAT_SHARE:
        raise DegenerateMesh("the closed mesh encloses no volume", stage="projection")


def _unit(x: F64) -> F64:
    n = float(np.linalg.norm(x))
    return x / n if n > PARALLEL_EPS else np.array([0.0, 1.0, 0.0])


def _centres(corner: list[list[F64]]) -> tuple[F64, F64]:
    """Centres (m, 3) and areas (m,) of the triangles of :func:`geometry.corners`."""
    areas = geometry.corner_areas(corner)
    if not areas.sum() > 0:
        raise EmptyMesh("the rigged faces have zero total area", stage="projection")
    centres: F64 = np.stack([(corner[0][k] + corner[1][k] + corner[2][k]) / 3.0
                             for k in range(3)], axis=1)  # tri.mean(axis=1)
    return centres, areas


def _pca(centres: F64, weights: F64) -> tuple[F64, F64]:
    """Least-variance direction and the (3, 3) principal axes (rows, major first)."""
    w = weights / weights.sum()
    mean = w @ centres
    x = centres - mean
    cov = (x * w[:, None]).T @ x
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, ::-1].T
    return axes[2], axes


def _surface_samples(corner: list[list[F64]], areas: F64, diameter: float,
                     rng: np.random.Generator) -> F64:
    """Area-uniform random points on the triangles of :func:`geometry.corners`, count
    scaled to the occupancy grid."""
    cell = diameter / GRID_CELLS
    count = int(np.clip(SAMPLES_PER_CELL * areas.sum() / cell**2, MIN_SAMPLES, MAX_SAMPLES))
    return geometry.sample_corners(corner, areas, count, rng)[0]


def used_vertices(faces: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """Sorted indices (k,) of the vertices that ``faces`` reference."""
    return np.flatnonzero(np.bincount(faces.ravel(), minlength=n) > 0).astype(np.int64)


def surface_samples(verts: F64, faces: NDArray[np.int64], count: int,
                    rng: np.random.Generator) -> F64:
    """(count, 3) area-uniform random points on the faces of the (n, 3) ``verts``."""
    return geometry.sample_surface(verts, faces, count, rng)[0]


def _diameter(points: F64) -> float:
    """Twice the largest distance from the centroid: a rotation-invariant size."""
    d = points - geometry.column_means(points)
    return float(2.0 * np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]).max()))


class _Raster:
    """Projected-area estimator: occupied cells of a fixed-size grid times cell area."""

    def __init__(self, pts: F64, cells: int, frame: F64) -> None:
        self.frame = frame
        self.centred = pts - pts.mean(axis=0)
        self.radius = float(np.sqrt((self.centred**2).sum(axis=1).max())) or 1.0
        self.cells = cells
        self.cell = 2.0 * self.radius / cells

    def subset(self, share: float, cells: int) -> _Raster:
        """A cheaper estimator on the first ``share`` of the (random) samples."""
        out = _Raster(self.centred[: max(1, int(len(self.centred) * share))], cells, self.frame)
        out.radius, out.cell = self.radius, 2.0 * self.radius / cells
        return out

    def areas(self, dirs: F64) -> F64:
        """Estimated projected area (k,) for unit directions (k, 3)."""
        dirs = np.atleast_2d(dirs)
        return np.concatenate([
            self._chunk(dirs[i:i + DIRECTION_CHUNK]) for i in range(0, len(dirs), DIRECTION_CHUNK)
        ])

    def _chunk(self, dirs: F64) -> F64:
        n = self.cells + 1
        a, b = _plane_axes(dirs, self.frame)
        ix = self._index(self.centred @ a.T)
        iy = self._index(self.centred @ b.T)
        ix *= n
        ix += iy
        offset: NDArray[np.signedinteger[Any]] = (np.arange(len(dirs)) * (n * n)).astype(ix.dtype)
        ix += offset[None, :]
        occupied = np.zeros(len(dirs) * n * n, bool)
        occupied[ix.ravel()] = True
        count = np.count_nonzero(occupied.reshape(len(dirs), -1), axis=1)
        result: F64 = count * self.cell**2
        return result

    def _index(self, coord: F64) -> NDArray[np.signedinteger[Any]]:
        """Cell index in [0, cells] (coordinates lie within +-radius), as int32 while that
        holds the flat index of a whole chunk, DIRECTION_CHUNK x (cells + 1)^2. ``coord``
        (a fresh product) is shifted and scaled in place."""
        wide = DIRECTION_CHUNK * (self.cells + 1) ** 2 >= 2**31
        coord += self.radius
        coord *= 1.0 / self.cell
        out: NDArray[np.signedinteger[Any]] = coord.astype(np.int64 if wide else np.int32)
        return out


def _plane_axes(dirs: F64, frame: F64) -> tuple[F64, F64]:
    """Two orthonormal in-plane axes (k, 3) each for unit directions (k, 3).

    Built from the mesh ``frame`` so that they turn with the mesh.
    """
    helper = np.where(np.abs(dirs @ frame[0])[:, None] < 0.9, frame[0][None], frame[1][None])
    a = np.cross(dirs, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return a, np.cross(dirs, a)


def _search(grid: _Raster, pca_axes: F64, up: F64, frame: F64,
            pca_area: float, pts: F64) -> tuple[F64, float, int]:
    """Best direction, its area and the number of directions evaluated.

    The PCA guess stands unless the search beats its score by SEARCH_GAIN_MIN (the
    estimator's noise); the winner is then snapped to an exactly upright or top view, and
    an upright one squared up with the figure (:func:`_square_up`).
    """
    cands = np.vstack([_fibonacci_hemisphere(HEMISPHERE_CANDIDATES) @ frame, pca_axes])
    areas = grid.subset(COARSE_SHARE, COARSE_CELLS).areas(cands)
    tried = len(cands)
    best, best_area = cands[np.argmax(_score(areas, cands, up))], 0.0
    radius = REFINE_START
    for _ in range(REFINE_ROUNDS):
        ring = np.vstack([best[None], _cone(best, frame, radius)])
        ring_areas = grid.areas(ring)
        tried += len(ring)
        k = int(np.argmax(_score(ring_areas, ring, up)))
        best, best_area = ring[k], float(ring_areas[k])
        radius *= 0.5
    pca_dir = pca_axes[2]
    if _score(np.array([best_area]), best[None], up)[0] < (1.0 + SEARCH_GAIN_MIN) * _score(
        np.array([pca_area]), pca_dir[None], up
    )[0]:
        best, best_area = pca_dir, pca_area
    best, best_area, extra = _snap(grid, best, best_area, up)
    best, best_area, square = _square_up(grid, best, best_area, up, pts)
    return best, best_area, tried + extra + square


def _score(areas: F64, dirs: F64, up: F64) -> F64:
    """Area, lightly penalised for looking along the up axis."""
    result: F64 = areas * (1.0 - UP_PENALTY * np.abs(dirs @ up))
    return result


def _snap(grid: _Raster, d: F64, area: float, up: F64) -> tuple[F64, float, int]:
    """Snap a nearly upright (or nearly top) view to exactly upright (top) if area allows."""
    c = float(d @ up)
    if abs(c) < np.sin(UPRIGHT_SNAP_ANGLE):
        target = _unit(d - c * up)
    elif abs(c) > np.cos(UPRIGHT_SNAP_ANGLE):
        target = up * np.sign(c)
    else:
        return d, area, 0
    snapped = float(grid.areas(target[None])[0])
    if snapped >= (1.0 - SNAP_TOLERANCE) * area:
        return target, snapped, 1
    return d, area, 1


def _square_up(grid: _Raster, d: F64, area: float, up: F64, pts: F64) -> tuple[F64, float, int]:
    """An upright view within SQUARE_ANGLE of a horizontal principal direction of the
    surface (a figure's front or side) turned onto it, if it loses at most SQUARE_TOLERANCE
    of the area; the direction, its area and the directions evaluated (0 or 1).

    Near-tied areas let the search settle anywhere in a flat basin: a bilateral figure's
    two mirrored best views lie a few degrees either side of its front, and which one wins
    changes with the tessellation. The principal directions do not. Only figures that
    stand on two or more feet are squared up; a footprint with two near-equal horizontal
    spreads (SQUARE_DISTINCT) has no such direction and is left be.
    """
    if abs(float(d @ up)) > PARALLEL_EPS:
        return d, area, 0
    flat = pts - np.outer(pts @ up, up)
    flat = flat - flat.mean(axis=0)
    vals, vecs = np.linalg.eigh(flat.T @ flat)
    horizontal = [k for k in range(3) if abs(float(vecs[:, k] @ up)) < 0.5]
    if len(horizontal) < 2 or vals[horizontal[0]] > SQUARE_DISTINCT * vals[horizontal[-1]]:
        return d, area, 0
    axes = [_unit(vecs[:, k] - float(vecs[:, k] @ up) * up) for k in (horizontal[0], horizontal[-1])]
    if _feet(flat @ np.stack(axes).T, pts @ up) < 2:  # a cup, a teapot, a bust: no figure
        return d, area, 0
    target = max(axes, key=lambda a: abs(float(a @ d)))
    c = float(target @ d)
    if abs(c) < np.cos(SQUARE_ANGLE) or abs(c) > SQUARE_SAME_COS:
        return d, area, 0
    target = target * np.sign(c)
    squared = float(grid.areas(target[None])[0])
    if squared >= (1.0 - SQUARE_TOLERANCE) * area:
        return target, squared, 1
    return d, area, 1


def _mesh_frame(pca_axes: F64, up: F64, pts: F64) -> F64:
    """(3, 3) rows (x, y, up): x is the PCA major axis made perpendicular to up."""
    x = pca_axes[0] - (pca_axes[0] @ up) * up
    if np.linalg.norm(x) < 1e-6:
        x = pca_axes[1] - (pca_axes[1] @ up) * up
    x = _unit(x) * _skew_sign(pts, _unit(x))
    return np.stack([x, np.cross(up, x), up])


def _skew_sign(pts: F64, axis: F64) -> float:
    """+1 or -1: the side of ``axis`` holding the longer tail of the samples."""
    s = _skewness(pts @ axis)
    return -1.0 if s < 0 else 1.0


def _skewness(x: F64) -> float:
    """Standardised third moment (cubes as products: pow costs 100x as much)."""
    x = x - x.mean()
    sq = x * x
    sd = float(np.sqrt(sq.mean()))
    return float((sq * x).mean() / sd**3) if sd > 0 else 0.0


def _fibonacci_hemisphere(k: int) -> F64:
    """(k, 3) near-uniform unit vectors with z >= 0 (z is the frame's up axis)."""
    i = np.arange(k) + 0.5
    z = 1.0 - i / k
    r = np.sqrt(1.0 - z**2)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _cone(d: F64, frame: F64, radius: float) -> F64:
    """REFINE_RING unit directions at angle ``radius`` around ``d``."""
    a = frame[0] - (frame[0] @ d) * d
    if np.linalg.norm(a) < 1e-6:
        a = frame[1] - (frame[1] @ d) * d
    a = _unit(a)
    b = np.cross(d, a)
    t = 2.0 * np.pi * np.arange(REFINE_RING) / REFINE_RING
    ring = np.cos(radius) * d + np.sin(radius) * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
    return np.asarray(ring / np.linalg.norm(ring, axis=1, keepdims=True), np.float64)


def _orient(d: F64, up: F64, pts: F64) -> F64:
    """Sign of the view direction: from above for top views, else toward the front.

    The front is the side holding the longer tail of the surface (toes, nose, belly); when
    that is ambiguous the larger world component is made positive.
    """
    c = float(d @ up)
    if abs(c) > TOP_VIEW_COS:
        return np.asarray(d * np.sign(c), np.float64)
    s = _skewness(pts @ d)
    if abs(s) > SKEW_MIN:
        return np.asarray(d * np.sign(s), np.float64)
    k = int(np.argmax(np.abs(d)))
    return d * (1.0 if d[k] >= 0 else -1.0)


def _basis(d: F64, up: F64, pts: F64) -> F64:
    """(3, 3) rows (u, v, d), right-handed, v the up axis projected on the image plane."""
    v = up - (up @ d) * d
    if np.linalg.norm(v) < 1e-6:
        v = _in_plane_major(d, pts)
    v = _unit(v)
    return np.stack([np.cross(v, d), v, d])


def _in_plane_major(d: F64, pts: F64) -> F64:
    """Major principal axis of the samples within the plane normal to ``d``, signed by skew."""
    a = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    a = _unit(a)
    b = np.cross(d, a)
    xy = (pts - pts.mean(axis=0)) @ np.stack([a, b]).T
    _, vecs = np.linalg.eigh(xy.T @ xy)
    axis = vecs[0, 1] * a + vecs[1, 1] * b
    return np.asarray(axis * _skew_sign(pts, _unit(axis)), np.float64)
