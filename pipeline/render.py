"""Stage pictures for debugging and docs: every stage result drawn as SVG (and PNG).

Each picture is first built as a :class:`Scene`, a short list of drawing primitives in
canvas pixels (+y down); :func:`scene_to_svg` and :func:`scene_to_png` emit the same scene,
so the SVG and PNG never disagree. Stage results in 2D use image coordinates (+y up), and
3D results are projected with the rows ``u, v`` of ``Projection.basis``. Pictures are drawn
as seen from the ``+d`` side (``u`` right, ``v`` up), so a larger depth is nearer.

Mesh drawings union the projected faces of each label into polygons with shapely after
snapping them to a pixel-sized grid, which keeps SVGs small on large meshes.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape, quoteattr

import numpy as np
import shapely
from numpy.typing import NDArray
from PIL import Image, ImageChops, ImageColor, ImageDraw, ImageFont
from scipy.spatial.transform import Rotation
from shapely.errors import GEOSException

from autoragdoll.pipeline.results import (
    ISOLATED,
    JUNCTION,
    SLEEVE,
    TERMINAL,
    TRIANGLE_CLASS_NAMES,
    Body,
    ChordalAxis,
    Mesh,
    PipelineResult,
    Projection,
    Ragdoll,
    Silhouette,
    Skeleton,
    Triangulation,
)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

CANVAS_PX = 800  # long side of the drawn content plus margins
MIN_SIDE_PX = 320  # short side never narrower (room for title and legend)
MARGIN_PX = 24.0
HEADER_PX = 44.0  # band above the content for the title and the legend
SNAP_PX = 1.0  # projected mesh vertices snap to this grid before the union
SIMPLIFY_PX = 0.5  # outline simplification tolerance
MIN_REGION_PX2 = 1.0  # mesh region polygons smaller than this are dropped
MAX_RING_POINTS = 4000  # silhouette ring points drawn (deterministic stride beyond)
OUTLINE_SEGMENTS = 64  # points on a projected ellipse, sphere or capsule cap
SEAM_PX = 0.8  # outline width that hides seams between adjacent mesh regions
SUPERSAMPLE = 2  # PNG anti-aliasing factor
DECIMALS = 1  # coordinates in SVG files
EPS = 1e-12

BACKGROUND = "#ffffff"
INK = "#222222"
MESH_FILL = "#d9d9d9"
MESH_FAINT = "#eeeeee"
MESH_EDGE = "#b0b0b0"
UNASSIGNED = "#bdbdbd"  # label -1
# Light fills so that the triangle edges stay readable.
CLASS_COLOURS: dict[int, str] = {
    JUNCTION: "#f4a582", SLEEVE: "#92c5de", TERMINAL: "#a6dba0", ISOLATED: "#c2a5cf",
}
SPINE, BRANCH, LEAF, JUNCTION_NODE = "#d62728", "#1f77b4", "#2ca02c", "#ff7f0e"
BONE, ROOT = "#1f4e79", "#d62728"
# Stable palette by label index (tab20 order, its two greys swapped for tab20b colours so
# that no label looks unassigned).
PALETTE: tuple[str, ...] = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#393b79",
    "#bcbd22", "#17becf", "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94",
    "#f7b6d2", "#637939", "#dbdb8d", "#9edae5",
)


# ---------------------------------------------------------------------------------------
# Scene primitives


@dataclass(frozen=True, slots=True)
class Area:
    """Filled region. polygons : tuple of ring tuples, each ring (k, 2) canvas px, the
    exterior first and then its holes."""

    polygons: tuple[tuple[F64, ...], ...]
    fill: str
    opacity: float = 1.0
    stroke: str | None = None
    stroke_width: float = 1.0
    role: str = ""


@dataclass(frozen=True, slots=True)
class Line:
    """Polyline. points : (k, 2) canvas px."""

    points: F64
    stroke: str
    width: float = 1.0
    role: str = ""


@dataclass(frozen=True, slots=True)
class Dot:
    """Filled circle at a canvas point."""

    center: tuple[float, float]
    radius: float
    fill: str
    stroke: str | None = None
    stroke_width: float = 1.0
    role: str = ""


@dataclass(frozen=True, slots=True)
class Label:
    """Text whose baseline starts at ``position``."""

    position: tuple[float, float]
    text: str
    fill: str = INK
    size: float = 11.0
    role: str = ""


Item = Area | Line | Dot | Label


@dataclass(frozen=True, slots=True)
class Scene:
    """A picture: canvas size in px and the primitives in drawing order."""

    width: int
    height: int
    items: tuple[Item, ...]
    background: str = BACKGROUND


@dataclass(frozen=True, slots=True)
class Frame:
    """Maps image coordinates (+y up) onto the canvas (+y down), content centred."""

    xmin: float
    ymax: float
    scale: float
    offset: tuple[float, float]
    width: int
    height: int

    def to_canvas(self, points: Any) -> F64:
        """(k, 2) image points -> (k, 2) canvas px."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        x = self.offset[0] + (p[:, 0] - self.xmin) * self.scale
        y = self.offset[1] + (self.ymax - p[:, 1]) * self.scale
        return np.stack([x, y], axis=1)


def fit_frame(points: Any) -> Frame:
    """Frame that fits the (k, 2) image points, margins and header into CANVAS_PX on the
    long side."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        p = np.zeros((1, 2))
    lo, hi = p.min(axis=0), p.max(axis=0)
    extent = hi - lo
    room = np.array([CANVAS_PX - 2.0 * MARGIN_PX, CANVAS_PX - 2.0 * MARGIN_PX - HEADER_PX])
    scale = float(np.min(room / np.maximum(extent, EPS)))
    size = extent * scale
    width = min(max(int(np.ceil(size[0] + 2.0 * MARGIN_PX - 1e-6)), MIN_SIDE_PX), CANVAS_PX)
    height = min(max(int(np.ceil(size[1] + 2.0 * MARGIN_PX + HEADER_PX - 1e-6)), MIN_SIDE_PX),
                 CANVAS_PX)
    offset = ((width - size[0]) / 2.0, HEADER_PX + (height - HEADER_PX - size[1]) / 2.0)
    return Frame(float(lo[0]), float(hi[1]), float(scale), (float(offset[0]), float(offset[1])),
                 width, height)


def palette(label: int) -> str:
    """Stable colour of a segment label; label -1 (unassigned) is grey."""
    return UNASSIGNED if label < 0 else PALETTE[label % len(PALETTE)]


def _header(title: str, legend: Sequence[tuple[str, str]] = ()) -> list[Item]:
    """Title on the first header line, colour swatches with names on the second."""
    items: list[Item] = [Label((MARGIN_PX, 18.0), title, INK, 13.0, "title")]
    x = MARGIN_PX
    for name, colour in legend:
        square = np.array([[x, 28.0], [x + 10.0, 28.0], [x + 10.0, 38.0], [x, 38.0]])
        items.append(Area(((square,),), colour, stroke=INK, stroke_width=0.5, role="legend"))
        items.append(Label((x + 14.0, 37.0), name, INK, 10.0, "legend"))
        x += 24.0 + 6.0 * len(name)
    return items


# ---------------------------------------------------------------------------------------
# Stage scenes


def _ring_polygons(sil: Silhouette) -> list[list[F64]]:
    """Rings grouped per polygon, exterior first."""
    groups: dict[int, list[tuple[bool, int]]] = {}
    for i, (poly, hole) in enumerate(zip(sil.ring_polygon, sil.ring_is_hole, strict=True)):
        groups.setdefault(int(poly), []).append((bool(hole), i))
    return [[np.asarray(sil.rings[i], np.float64) for _, i in sorted(g)] for _, g in
            sorted(groups.items())]


def silhouette_scene(sil: Silhouette) -> Scene:
    """Filled outline with its holes, and the ring points as dots."""
    polys = _ring_polygons(sil)
    rings = [r for poly in polys for r in poly]
    frame = fit_frame(np.concatenate(rings) if rings else np.zeros((1, 2)))
    area = Area(tuple(tuple(frame.to_canvas(r) for r in poly) for poly in polys),
                "#cfe2f3", stroke=BONE, stroke_width=1.5, role="silhouette")
    pts = frame.to_canvas(np.concatenate(rings)) if rings else np.zeros((0, 2))
    stride = int(np.ceil(len(pts) / MAX_RING_POINTS)) if len(pts) > MAX_RING_POINTS else 1
    dots = [Dot((float(x), float(y)), 1.6, BONE, role="ring-point") for x, y in pts[::stride]]
    title = (f"silhouette: {sil.method}, {len(polys)} polygon(s), "
             f"{int(np.count_nonzero(sil.ring_is_hole))} hole(s), {len(pts)} ring points, "
             f"area {sil.area:.4g}")
    return Scene(frame.width, frame.height, (*_header(title), area, *dots))


def _triangle_area(tri: Triangulation, frame: Frame, mask: Any, fill: str, stroke: str,
                   width: float, role: str) -> Area:
    corners = frame.to_canvas(tri.points[tri.triangles[mask]].reshape(-1, 2)).reshape(-1, 3, 2)
    return Area(tuple((c,) for c in corners), fill, stroke=stroke, stroke_width=width, role=role)


def triangulation_scene(tri: Triangulation) -> Scene:
    """Triangles coloured by class, one filled group per class, with a legend."""
    frame = fit_frame(tri.points)
    kinds = np.asarray(tri.kinds, np.int64)
    counts = np.bincount(kinds, minlength=len(TRIANGLE_CLASS_NAMES))
    groups = [
        _triangle_area(tri, frame, kinds == k, CLASS_COLOURS[k], "#555555", 0.6,
                       f"triangles {TRIANGLE_CLASS_NAMES[k]}")
        for k in range(len(TRIANGLE_CLASS_NAMES)) if counts[k]
    ]
    legend = [(f"{name} ({counts[k]})", CLASS_COLOURS[k])
              for k, name in enumerate(TRIANGLE_CLASS_NAMES)]
    title = f"triangulation: {len(tri.triangles)} triangles, {len(tri.points)} outline points"
    return Scene(frame.width, frame.height, (*_header(title, legend), *groups))


def chordal_axis_scene(tri: Triangulation, axis: ChordalAxis) -> Scene:
    """Faint triangulation, branches as polylines (spine highlighted), leaf/junction nodes."""
    parts = [tri.points, axis.nodes.reshape(-1, 2), *axis.branches]
    frame = fit_frame(np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in parts]))
    faint = _triangle_area(tri, frame, slice(None), "#f2f2f2", "#cccccc", 0.5, "triangulation")
    order = sorted(range(len(axis.branches)), key=lambda i: bool(axis.spine[i]))
    lines = [
        Line(frame.to_canvas(axis.branches[i]), SPINE if axis.spine[i] else BRANCH,
             3.0 if axis.spine[i] else 2.0, "spine" if axis.spine[i] else "branch")
        for i in order
    ]
    nodes = frame.to_canvas(axis.nodes)
    dots = [
        Dot((float(x), float(y)), 4.0, LEAF if deg == 1 else JUNCTION_NODE, INK, 0.8,
            "leaf" if deg == 1 else "junction")
        for (x, y), deg in zip(nodes, axis.node_degree, strict=True)
    ]
    legend = [("spine", SPINE), ("branch", BRANCH), ("leaf", LEAF), ("junction", JUNCTION_NODE)]
    title = (f"chordal axis: {len(axis.branches)} branches "
             f"({axis.branches_before_pruning} before pruning), {int(np.sum(axis.spine))} spine")
    return Scene(frame.width, frame.height, (*_header(title, legend), faint, *lines, *dots))


# ---------------------------------------------------------------------------------------
# Mesh regions


@dataclass(frozen=True, slots=True)
class Region:
    """The projected faces of one label, unioned, in image coordinates."""

    label: int
    depth: float  # mean depth of the label's faces
    geometry: Any  # shapely (Multi)Polygon


def project(points: Any, proj: Projection) -> tuple[F64, F64]:
    """(k, 3) world points -> (k, 2) image points and (k,) depths along ``d``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    basis = np.asarray(proj.basis, dtype=np.float64)
    return p @ basis[:2].T, p @ basis[2]


# Corner cells of a face with mixed labels: two triangles per corner, made of the
# corner, the midpoints of its two edges and the centroid. Indices into the seven points
# (a, b, c, m_ab, m_bc, m_ca, g); each cell takes the label of its first point.
CORNER_CELLS = np.array(
    [[0, 3, 6], [0, 6, 5], [1, 4, 6], [1, 6, 3], [2, 5, 6], [2, 6, 4]], np.int64
)


def _labelled_triangles(corners: F64, corner_labels: I64) -> tuple[F64, I64, I64]:
    """Split faces whose corners disagree into corner cells, so that each vertex label
    covers the part of the face nearest to it.

    corners : (m, 3, 2), corner_labels : (m, 3)
    Returns (t, 3, 2) triangles, (t,) labels and (t,) source face of each triangle.
    """
    lab = corner_labels
    uniform = (lab[:, 0] == lab[:, 1]) & (lab[:, 1] == lab[:, 2])
    mixed = np.flatnonzero(~uniform)
    c = corners[mixed]
    seven = np.concatenate(
        [c, (c + np.roll(c, -1, axis=1)) / 2.0, c.mean(axis=1, keepdims=True)], axis=1
    )
    cells = seven[:, CORNER_CELLS].reshape(-1, 3, 2)
    cell_labels = lab[mixed][:, CORNER_CELLS[:, 0]].ravel()
    keep = np.flatnonzero(uniform)
    return (np.concatenate([corners[keep], cells]),
            np.concatenate([lab[keep, 0], cell_labels]),
            np.concatenate([keep, np.repeat(mixed, len(CORNER_CELLS))]))


def _closed_and_oriented(faces: I64, n: int) -> bool:
    """Every directed edge appears once and its reverse once: a closed, consistently wound
    surface, whose faces turned towards any viewer cover its whole projection."""
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    code = np.sort(edges[:, 0] * n + edges[:, 1])
    if len(code) == 0 or bool((code[1:] == code[:-1]).any()):
        return False
    reverse = edges[:, 1] * n + edges[:, 0]
    at = np.minimum(np.searchsorted(code, reverse), len(code) - 1)
    return bool((code[at] == reverse).all())


def _facing_faces(mesh: Mesh, proj: Projection) -> NDArray[np.bool_]:
    """Faces turned towards the viewer on a closed, consistently wound mesh (half the work
    for the same union); every face otherwise."""
    faces = np.asarray(mesh.faces, np.int64)
    v = np.asarray(mesh.vertices, np.float64)
    if not _closed_and_oriented(faces, len(v)):
        return np.ones(len(faces), dtype=bool)
    normal = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    return np.asarray(normal @ np.asarray(proj.basis, np.float64)[2] >= 0.0)


def _union(corners: F64, grid: float) -> Any:
    """Union of (t, 3, 2) triangles whose corners lie on the grid."""
    keys = np.unique(np.round(corners / grid).astype(np.int64).reshape(-1, 6), axis=0)
    polys = shapely.polygons(keys.reshape(-1, 3, 2).astype(np.float64) * grid)
    try:
        merged = shapely.union_all(polys)
    except GEOSException:
        merged = shapely.union_all(polys, grid_size=grid)
    merged = shapely.simplify(merged, grid * SIMPLIFY_PX / SNAP_PX)
    smallest = MIN_REGION_PX2 * (grid / SNAP_PX) ** 2
    parts = [
        shapely.Polygon(g.exterior, [h for h in g.interiors if shapely.Polygon(h).area >= smallest])
        for g in shapely.get_parts(merged) if isinstance(g, shapely.Polygon) and g.area >= smallest
    ]
    return shapely.MultiPolygon(parts) if parts else shapely.MultiPolygon()


def mesh_regions(mesh: Mesh, proj: Projection, labels: Any = None) -> list[Region]:
    """Projected mesh faces unioned per vertex label (one region when ``labels`` is None),
    far to near. A face whose corners disagree is shared out among its corners' labels.

    labels : (n,) int64 per-vertex label, -1 for unassigned
    """
    v2, depth = project(mesh.vertices, proj)
    n = len(v2)
    faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    lab = np.zeros(n, np.int64) if labels is None else np.asarray(labels, np.int64)
    if lab.shape != (n,):
        raise ValueError(f"labels must have shape ({n},), got {lab.shape}")
    if len(faces) == 0:
        return []
    lo, hi = v2.min(axis=0), v2.max(axis=0)
    grid = max(float((hi - lo).max()), EPS) / (CANVAS_PX - 2.0 * MARGIN_PX) * SNAP_PX
    facing = np.flatnonzero(_facing_faces(mesh, proj))
    faces = faces[facing]
    snapped = np.round((v2 - lo) / grid) * grid
    tris, tri_label, tri_face = _labelled_triangles(snapped[faces], lab[faces])
    tris = np.round(tris / grid) * grid
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    keep = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > EPS * grid * grid
    corners, face_label = tris[keep], tri_label[keep]
    face_depth = depth[faces[tri_face[keep]]].mean(axis=1)
    regions = []
    for label in np.unique(face_label):
        sel = face_label == label
        geom = _union(corners[sel], grid)
        if not geom.is_empty:
            regions.append(Region(int(label), float(face_depth[sel].mean()),
                                  shapely.transform(geom, lambda c: c + lo)))
    return sorted(regions, key=lambda r: (r.depth, r.label))


def _region_bounds(regions: Iterable[Region]) -> F64:
    """(2k, 2) corners of the regions' bounding boxes."""
    b = [np.asarray(r.geometry.bounds, np.float64).reshape(2, 2) for r in regions]
    return np.concatenate(b) if b else np.zeros((0, 2))


def _region_area(region: Region, frame: Frame, fill: str, *, opacity: float = 1.0,
                 stroke: str | None = None, width: float = 0.6, role: str = "") -> Area:
    polys = tuple(
        tuple(frame.to_canvas(np.asarray(r.coords)[:-1]) for r in (p.exterior, *p.interiors))
        for p in shapely.get_parts(region.geometry)
    )
    return Area(polys, fill, opacity, stroke, width, role)


def skeleton_scene(mesh: Mesh, proj: Projection, skel: Skeleton,
                   regions: list[Region] | None = None) -> Scene:
    """Flat grey mesh, bones as lines, joints as named dots, the root highlighted.

    regions : precomputed ``mesh_regions(mesh, proj)``
    """
    regions = mesh_regions(mesh, proj) if regions is None else regions
    joints, _ = project(skel.positions, proj)
    frame = fit_frame(np.concatenate([_region_bounds(regions), joints]))
    body = [_region_area(r, frame, MESH_FILL, role="mesh") for r in regions]
    pos = frame.to_canvas(joints)
    bones = [Line(pos[[a, b]], BONE, 2.5, "bone") for a, b in skel.bones]
    dots, names = [], []
    for i, (x, y) in enumerate(pos):
        root = i == skel.root
        dots.append(Dot((float(x), float(y)), 6.0 if root else 3.5, ROOT if root else "#ffffff",
                        BONE, 1.2, "joint root" if root else "joint"))
        names.append(Label((float(x) + 6.0, float(y) - 5.0), skel.names[i], INK, 9.0, "joint-name"))
    title = f"skeleton: {len(skel.names)} joints, root {skel.names[skel.root]!r}"
    legend = [("root", ROOT), ("bone", BONE)]
    return Scene(frame.width, frame.height, (*_header(title, legend), *body, *bones, *dots, *names))


def decomposition_scene(mesh: Mesh, proj: Projection, seg: Any, *, title: str = "segments",
                        names: Sequence[str] = ()) -> Scene:
    """Mesh faces coloured per segment label (painter's order by mean depth), each region
    tagged with its label, or with ``names[label]`` when names are given.

    seg : (n,) int64 per-vertex label, e.g. Decomposition.vertex_branch or
        Skeleton.vertex_joint; -1 is drawn grey
    """
    regions = mesh_regions(mesh, proj, seg)
    frame = fit_frame(_region_bounds(regions))
    # Each region is outlined in its own colour so that no background seam shows between
    # neighbouring regions.
    areas = [_region_area(r, frame, palette(r.label), stroke=palette(r.label), width=SEAM_PX,
                          role=f"segment s{r.label}")
             for r in regions]
    tags = []
    for r in regions:
        if r.label >= 0:
            biggest = max(shapely.get_parts(r.geometry), key=lambda g: g.area)
            at = frame.to_canvas(np.asarray(biggest.representative_point().coords))[0]
            text = names[r.label] if r.label < len(names) else str(r.label)
            tags.append(Label((float(at[0]), float(at[1])), text, INK, 9.0, "segment-label"))
    labelled = sum(r.label >= 0 for r in regions)
    head = _header(f"{title}: {labelled} labels" + (", grey = unassigned" if labelled < len(regions)
                                                     else ""))
    return Scene(frame.width, frame.height, (*head, *areas, *tags))


# ---------------------------------------------------------------------------------------
# Rigid bodies


def _unit_circle(k: int = OUTLINE_SEGMENTS) -> F64:
    t = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    return np.stack([np.cos(t), np.sin(t)], axis=1)


def body_outline(body: Body, proj: Projection) -> F64:
    """(k, 2) image-coordinate outline of the body's orthographic shadow on the (u, v) plane.

    Every shape is convex, so the outline is the convex hull of its shadow's boundary
    points: an ellipse for an ellipsoid (``P R diag(r)`` maps the unit disc onto it), a
    circle for a sphere, two circles for a capsule and eight corners for a box.
    """
    plane = np.asarray(proj.basis, np.float64)[:2]
    rot = Rotation.from_quat(np.asarray(body.rotation, np.float64)).as_matrix()
    centre = plane @ np.asarray(body.position, np.float64)
    size = np.asarray(body.size, np.float64).ravel()
    circle = _unit_circle()
    if body.shape == "sphere":
        pts = centre + size[0] * circle
    elif body.shape == "ellipsoid":
        m = plane @ rot @ np.diag(size[:3])
        evals, evecs = np.linalg.eigh(m @ m.T)
        pts = centre + circle @ (evecs * np.sqrt(np.clip(evals, 0.0, None))).T
    elif body.shape == "capsule":
        half = size[1] * (plane @ rot[:, 1])
        pts = np.concatenate([centre + half + size[0] * circle, centre - half + size[0] * circle])
    elif body.shape == "box":
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        pts = centre + (signs * size[:3]) @ (plane @ rot).T
    else:
        raise ValueError(f"unknown body shape {body.shape!r} (body {body.name!r})")
    hull = shapely.MultiPoint(pts).convex_hull
    if not isinstance(hull, shapely.Polygon):
        return np.asarray(hull.coords, np.float64).reshape(-1, 2)
    return np.asarray(hull.exterior.coords, np.float64)[:-1]


def bodies_scene(mesh: Mesh, proj: Projection, doll: Ragdoll,
                 regions: list[Region] | None = None) -> Scene:
    """Faint mesh and each rigid body's projected outline, coloured by body index.

    regions : precomputed ``mesh_regions(mesh, proj)``
    """
    regions = mesh_regions(mesh, proj) if regions is None else regions
    outlines = [body_outline(b, proj) for b in doll.bodies]
    frame = fit_frame(np.concatenate([_region_bounds(regions), *outlines]))
    faint = [_region_area(r, frame, MESH_FAINT, stroke=MESH_EDGE, width=1.0, role="mesh")
             for r in regions]
    shapes: list[Item] = []
    for i, (b, o) in enumerate(zip(doll.bodies, outlines, strict=True)):
        pts = frame.to_canvas(o)
        if len(pts) >= 3:
            shapes.append(Area(((pts,),), palette(i), 0.35, palette(i), 1.5, f"body {b.shape}"))
        else:
            shapes.append(Line(pts, palette(i), 1.5, f"body {b.shape}"))
    kinds = sorted({b.shape for b in doll.bodies})
    title = f"ragdoll: {len(doll.bodies)} bodies ({', '.join(kinds)}), {len(doll.constraints)} joints"
    return Scene(frame.width, frame.height, (*_header(title), *faint, *shapes))


# ---------------------------------------------------------------------------------------
# Emitters


def _num(x: float) -> str:
    return f"{round(float(x), DECIMALS) + 0.0:.{DECIMALS}f}"


def _coords(points: F64, sep: str = " ") -> str:
    return sep.join(f"{_num(x)},{_num(y)}" for x, y in points)


def _role(role: str) -> str:
    return f" class={quoteattr(role)}" if role else ""


def _stroke_attrs(stroke: str | None, width: float) -> str:
    return f' stroke="{stroke}" stroke-width="{_num(width)}"' if stroke else ""


def _svg_item(item: Item) -> str:
    if isinstance(item, Area):
        d = " ".join(f"M{_coords(r, ' L')}Z" for poly in item.polygons for r in poly if len(r) >= 3)
        alpha = "" if item.opacity >= 1.0 else f' fill-opacity="{item.opacity:.2f}"'
        return (f'<path{_role(item.role)} d="{d}" fill="{item.fill}"{alpha} fill-rule="evenodd"'
                f'{_stroke_attrs(item.stroke, item.stroke_width)} stroke-linejoin="round"/>')
    if isinstance(item, Line):
        return (f'<polyline{_role(item.role)} points="{_coords(item.points)}" fill="none"'
                f'{_stroke_attrs(item.stroke, item.width)} stroke-linejoin="round"'
                f' stroke-linecap="round"/>')
    if isinstance(item, Dot):
        x, y = item.center
        return (f'<circle{_role(item.role)} cx="{_num(x)}" cy="{_num(y)}" r="{_num(item.radius)}"'
                f' fill="{item.fill}"{_stroke_attrs(item.stroke, item.stroke_width)}/>')
    x, y = item.position
    return (f'<text{_role(item.role)} x="{_num(x)}" y="{_num(y)}" font-size="{_num(item.size)}"'
            f' font-family="sans-serif" fill="{item.fill}">{escape(item.text)}</text>')


def scene_to_svg(scene: Scene) -> str:
    """The scene as standalone SVG text."""
    w, h = scene.width, scene.height
    lines = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">',
        f'<rect width="{w}" height="{h}" fill="{scene.background}"/>',
        *(_svg_item(item) for item in scene.items),
        "</svg>",
    ]
    return "\n".join(lines) + "\n"


def _flat(points: F64, s: int) -> list[float]:
    return (np.asarray(points, np.float64) * s).ravel().tolist()


def _fill_mask(size: tuple[int, int], area: Area, s: int) -> Image.Image:
    """Coverage mask of the area's polygons, holes cut out, scaled by its opacity."""
    value = int(round(255 * min(max(area.opacity, 0.0), 1.0)))
    mask = Image.new("L", size, 0)
    draw = ImageDraw.Draw(mask)
    for poly in area.polygons:
        if len(poly[0]) < 3:
            continue
        if len(poly) == 1:
            draw.polygon(_flat(poly[0], s), fill=value)
            continue
        lo = np.floor(poly[0].min(axis=0) * s).astype(int) - 1
        hi = np.ceil(poly[0].max(axis=0) * s).astype(int) + 1
        box = (int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1]))
        sub = Image.new("L", (box[2] - box[0], box[3] - box[1]), 0)
        sub_draw = ImageDraw.Draw(sub)
        for k, ring in enumerate(poly):
            if len(ring) >= 3:
                sub_draw.polygon(_flat(ring * s - lo, 1), fill=0 if k else value)
        mask.paste(ImageChops.lighter(mask.crop(box), sub), box)
    return mask


def _draw_item(img: Image.Image, draw: ImageDraw.ImageDraw, item: Item, s: int) -> None:
    if isinstance(item, Area):
        img.paste(ImageColor.getrgb(item.fill), (0, 0), _fill_mask(img.size, item, s))
        if item.stroke:
            width = max(1, round(item.stroke_width * s))
            for poly in item.polygons:
                for ring in poly:
                    closed = np.concatenate([ring, ring[:1]])
                    draw.line(_flat(closed, s), fill=item.stroke, width=width, joint="curve")
    elif isinstance(item, Line):
        if len(item.points) < 2:
            return
        draw.line(_flat(item.points, s), fill=item.stroke, width=max(1, round(item.width * s)),
                  joint="curve")
    elif isinstance(item, Dot):
        x, y, r = item.center[0] * s, item.center[1] * s, item.radius * s
        draw.ellipse((x - r, y - r, x + r, y + r), fill=item.fill, outline=item.stroke,
                     width=max(1, round(item.stroke_width * s)) if item.stroke else 0)
    else:
        font = ImageFont.load_default(size=item.size * s)
        x, y = item.position
        draw.text((x * s, y * s), item.text, fill=item.fill, font=font, anchor="ls")


def scene_to_image(scene: Scene) -> Image.Image:
    """The scene rasterised with PIL (RGB, scene size), anti-aliased by supersampling."""
    s = SUPERSAMPLE
    img = Image.new("RGB", (scene.width * s, scene.height * s), scene.background)
    draw = ImageDraw.Draw(img)
    for item in scene.items:
        _draw_item(img, draw, item, s)
    return img.resize((scene.width, scene.height), Image.Resampling.LANCZOS)


def scene_to_png(scene: Scene) -> bytes:
    """The scene as PNG bytes."""
    buf = io.BytesIO()
    scene_to_image(scene).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------
# Public SVG functions


def silhouette_svg(sil: Silhouette) -> str:
    """SVG of the silhouette: filled outline, holes, ring points."""
    return scene_to_svg(silhouette_scene(sil))


def triangulation_svg(tri: Triangulation) -> str:
    """SVG of the triangulation coloured by triangle class, with a legend."""
    return scene_to_svg(triangulation_scene(tri))


def chordal_axis_svg(tri: Triangulation, axis: ChordalAxis) -> str:
    """SVG of the chordal axis over the faint triangulation."""
    return scene_to_svg(chordal_axis_scene(tri, axis))


def skeleton_svg(mesh: Mesh, proj: Projection, skel: Skeleton) -> str:
    """SVG of the animation skeleton over the projected mesh."""
    return scene_to_svg(skeleton_scene(mesh, proj, skel))


def decomposition_svg(mesh: Mesh, proj: Projection, seg: NDArray[np.int64]) -> str:
    """SVG of the mesh coloured per vertex segment label ``seg`` (n,)."""
    return scene_to_svg(decomposition_scene(mesh, proj, seg))


def bodies_svg(mesh: Mesh, proj: Projection, doll: Ragdoll) -> str:
    """SVG of the ragdoll's rigid bodies projected over the faint mesh."""
    return scene_to_svg(bodies_scene(mesh, proj, doll))


def result_scenes(result: PipelineResult) -> dict[str, Scene]:
    """Every stage picture of a run, by file stem."""
    mesh, proj = result.mesh, result.projection
    whole = mesh_regions(mesh, proj)
    scenes = {
        "silhouette": silhouette_scene(result.silhouette),
        "triangulation": triangulation_scene(result.triangulation),
        "chordal_axis": chordal_axis_scene(result.triangulation, result.axis),
        "skeleton": skeleton_scene(mesh, proj, result.skeleton, whole),
        "decomposition": decomposition_scene(mesh, proj, result.decomposition.vertex_branch,
                                             title="decomposition (curve-skeleton branches)"),
        "joint_segments": decomposition_scene(mesh, proj, result.skeleton.vertex_joint,
                                              title="vertex joints (bone segments)",
                                              names=result.skeleton.names),
    }
    scenes["bodies"] = bodies_scene(mesh, proj, result.ragdoll, whole)
    return scenes


DEBUG_PICTURES: tuple[str, ...] = ("silhouette", "triangulation", "chordal_axis", "skeleton",
                                   "decomposition", "joint_segments", "bodies")


DEBUG_PREFIX = "debug_"


def debug_artifact_name(stem: str) -> str:
    """Artifact name of a stage picture as PNG."""
    return f"{DEBUG_PREFIX}{stem}.png"


def debug_pngs(result: PipelineResult) -> dict[str, bytes]:
    """Every stage picture of a run as PNG bytes, by artifact name."""
    return {debug_artifact_name(stem): scene_to_png(scene)
            for stem, scene in result_scenes(result).items()}


def render_all(result: PipelineResult, outdir: Path, *, png: bool = False) -> list[Path]:
    """Write every stage picture of a run as ``<stage>.svg`` (and ``.png``) into ``outdir``.

    Writes silhouette, triangulation, chordal_axis, skeleton, decomposition,
    joint_segments and bodies. Returns the paths written.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, scene in result_scenes(result).items():
        svg = outdir / f"{stem}.svg"
        svg.write_text(scene_to_svg(scene), encoding="utf-8")
        written.append(svg)
        if png:
            path = outdir / f"{stem}.png"
            path.write_bytes(scene_to_png(scene))
            written.append(path)
    return written
