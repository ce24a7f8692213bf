"""Stage pictures: SVGs parse, hold the expected elements inside the canvas, PNGs match."""

from __future__ import annotations

import io
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import shapely
from PIL import Image
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import render, samples
from autoragdoll.pipeline.results import (
    TRIANGLE_CLASS_NAMES,
    Body,
    ChordalAxis,
    ContactFriction,
    Mesh,
    Projection,
    Ragdoll,
    Silhouette,
    Skeleton,
    Triangulation,
    frozen_array,
)

SVG = "{http://www.w3.org/2000/svg}"
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")
AREA_TOLERANCE = 0.03  # union/outline area vs the exact value, relative
OUTLINE_TOLERANCE = 0.01  # body outline vs a dense sampling of its surface, relative


# ---------------------------------------------------------------------------------------
# Stage results built by hand from a procedural sample


def identity_projection(mesh: Mesh) -> Projection:
    """u = x, v = y, d = z."""
    v = np.asarray(mesh.vertices)
    outline = shapely.union_all(shapely.polygons(v[mesh.faces][:, :, :2]))
    return Projection(basis=frozen_array(np.eye(3)), points=frozen_array(v[:, :2]),
                      depth=frozen_array(v[:, 2]), area=float(outline.area),
                      pca_area=float(outline.area))


def make_silhouette(mesh: Mesh, proj: Projection) -> Silhouette:
    """Union of the projected faces, as rings with their nearest mesh vertex."""
    geom = shapely.union_all(shapely.polygons(proj.points[mesh.faces]))
    tree = cKDTree(proj.points)
    rings, polygon, hole = [], [], []
    for i, poly in enumerate(shapely.get_parts(geom)):
        for k, ring in enumerate((poly.exterior, *poly.interiors)):
            rings.append(frozen_array(np.asarray(ring.coords)[:-1]))
            polygon.append(i)
            hole.append(k > 0)
    return Silhouette(rings=tuple(rings), ring_polygon=frozen_array(polygon, np.int64),
                      ring_is_hole=frozen_array(hole, np.bool_), area=float(geom.area),
                      method="contour", alpha=0.0, geometry=geom,
                      ring_vertex=tuple(frozen_array(tree.query(r)[1], np.int64) for r in rings))


def make_triangulation(outline: shapely.Polygon) -> Triangulation:
    """Constrained Delaunay triangulation of a simple polygon, classes by outline edges."""
    tris = shapely.get_parts(shapely.constrained_delaunay_triangles(outline))
    corners = np.array([np.asarray(t.exterior.coords)[:3] for t in tris])
    points, inverse = np.unique(corners.reshape(-1, 2), axis=0, return_inverse=True)
    triangles = inverse.reshape(-1, 3)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    triangles[area < 0] = triangles[area < 0][:, ::-1]
    edge_owner: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for t, tri in enumerate(triangles):
        for e in range(3):
            a, b = int(tri[e]), int(tri[(e + 1) % 3])
            edge_owner.setdefault((min(a, b), max(a, b)), []).append((t, e))
    neighbors = -np.ones_like(triangles)
    for owners in edge_owner.values():
        if len(owners) == 2:
            (t0, e0), (t1, e1) = owners
            neighbors[t0, e0], neighbors[t1, e1] = t1, t0
    kinds = (neighbors < 0).sum(axis=1)
    return Triangulation(points=frozen_array(points), triangles=frozen_array(triangles, np.int64),
                         neighbors=frozen_array(neighbors, np.int64),
                         kinds=frozen_array(kinds, np.int64), spacing=0.05,
                         point_vertex=frozen_array(np.zeros(len(points)), np.int64))


def make_axis(skel: Skeleton) -> ChordalAxis:
    """Axis of the true skeleton's front view: torso spine and four limbs from the chest/pelvis."""
    index = {n: i for i, n in enumerate(skel.names)}
    xy = np.asarray(skel.positions)[:, :2]
    paths = [
        ["pelvis", "chest", "neck", "head"],
        ["chest", "shoulder_l", "elbow_l", "wrist_l", "hand_l"],
        ["chest", "shoulder_r", "elbow_r", "wrist_r", "hand_r"],
        ["pelvis", "hip_l", "knee_l", "ankle_l"],
        ["pelvis", "hip_r", "knee_r", "ankle_r"],
    ]
    ends = sorted({p[0] for p in paths} | {p[-1] for p in paths})
    node = {n: i for i, n in enumerate(ends)}
    branch_nodes = np.array([[node[p[0]], node[p[-1]]] for p in paths], np.int64)
    degree = np.bincount(branch_nodes.ravel(), minlength=len(ends))
    return ChordalAxis(
        nodes=frozen_array(xy[[index[n] for n in ends]]), node_degree=frozen_array(degree, np.int64),
        branches=tuple(frozen_array(xy[[index[n] for n in p]]) for p in paths),
        branch_nodes=frozen_array(branch_nodes, np.int64),
        branch_radius=tuple(frozen_array(np.full(len(p), 0.05)) for p in paths),
        spine=frozen_array([True, False, False, False, False], np.bool_),
        branches_before_pruning=7,
    )


def make_body(name: str, shape: str, size: list[float], position: list[float],
              rotation: np.ndarray) -> Body:
    return Body(name=name, joint=0, shape=shape, size=frozen_array(size, np.float64),
                position=frozen_array(position, np.float64), rotation=frozen_array(rotation),
                mass=1.0, inertia=frozen_array(np.ones(3)), linear_damping=0.05,
                angular_damping=0.1, friction=ContactFriction(0.9, 0.01, 0.01))


def make_ragdoll() -> Ragdoll:
    """One body of each shape, rotated off the axes."""
    rot = Rotation.from_euler("xyz", [30.0, 40.0, 50.0], degrees=True).as_quat()
    bodies = (
        make_body("torso", "ellipsoid", [0.2, 0.3, 0.1], [0.0, 1.2, 0.0], rot),
        make_body("thigh_l", "capsule", [0.07, 0.18], [0.1, 0.7, 0.0], rot),
        make_body("head", "sphere", [0.11], [0.0, 1.64, 0.0], np.array([0.0, 0.0, 0.0, 1.0])),
        make_body("hand_l", "box", [0.06, 0.03, 0.02], [0.78, 1.42, 0.0], rot),
    )
    return Ragdoll(bodies=bodies, constraints=(), disabled_collisions=(), root=0,
                   up=frozen_array([0.0, 1.0, 0.0]), gravity=9.81, vertical_span=(0.5, 1.8),
                   friction=ContactFriction(0.9, 0.01, 0.01))


@pytest.fixture(scope="module")
def stages() -> dict[str, object]:
    sample = samples.make("humanoid", segments=16)
    mesh = samples.to_mesh(sample)
    proj = identity_projection(mesh)
    sil = make_silhouette(mesh, proj)
    skel = samples.true_skeleton(sample)
    tri = make_triangulation(shapely.simplify(shapely.get_parts(sil.geometry)[0], 0.02))
    return {"mesh": mesh, "proj": proj, "sil": sil, "skel": skel, "tri": tri,
            "axis": make_axis(skel), "doll": make_ragdoll()}


# ---------------------------------------------------------------------------------------
# Helpers over parsed SVG


def parse(svg: str) -> ET.Element:
    root = ET.fromstring(svg)
    assert root.tag == SVG + "svg"
    return root


def elements(root: ET.Element, tag: str, role: str | None = None) -> list[ET.Element]:
    found = root.iter(SVG + tag)
    return [e for e in found if role is None or role in e.get("class", "").split()]


def canvas_coordinates(root: ET.Element) -> np.ndarray:
    """Every x, y drawn by paths, polylines, circles and texts, (k, 2)."""
    values: list[float] = []
    for e in root.iter():
        if e.tag == SVG + "path":
            values += map(float, NUMBER.findall(e.get("d", "")))
        elif e.tag == SVG + "polyline":
            values += map(float, NUMBER.findall(e.get("points", "")))
        elif e.tag == SVG + "circle":
            values += [float(e.get("cx", "nan")), float(e.get("cy", "nan"))]
        elif e.tag == SVG + "text":
            values += [float(e.get("x", "nan")), float(e.get("y", "nan"))]
    return np.asarray(values).reshape(-1, 2)


def assert_inside_canvas(root: ET.Element) -> None:
    xy = canvas_coordinates(root)
    w, h = float(root.get("width", "0")), float(root.get("height", "0"))
    assert len(xy) > 0
    assert np.isfinite(xy).all()
    assert (xy >= 0).all() and (xy[:, 0] <= w).all() and (xy[:, 1] <= h).all()
    assert max(w, h) == render.CANVAS_PX


def path_polygon(d: str) -> shapely.Geometry:
    """Even-odd area of an SVG path made of closed 'M x,y L x,y ... Z' rings."""
    geom = shapely.Polygon()
    for ring in d.split("Z"):
        xy = np.asarray(list(map(float, NUMBER.findall(ring)))).reshape(-1, 2)
        if len(xy) >= 3:
            geom = shapely.symmetric_difference(geom, shapely.make_valid(shapely.Polygon(xy)))
    return geom


# ---------------------------------------------------------------------------------------
# Tests


def test_silhouette_svg_draws_outline_and_every_ring_point(stages):
    sil = stages["sil"]
    root = parse(render.silhouette_svg(sil))
    assert_inside_canvas(root)
    (outline,) = elements(root, "path", "silhouette")
    assert len(elements(root, "circle", "ring-point")) == sum(len(r) for r in sil.rings)
    frame = render.fit_frame(np.concatenate(sil.rings))
    drawn = path_polygon(outline.get("d", "")).area / frame.scale**2
    assert drawn == pytest.approx(sil.area, rel=AREA_TOLERANCE)


def test_silhouette_holes_are_cut_out():
    square = shapely.Polygon([(0, 0), (4, 0), (4, 4), (0, 4)], [[(1, 1), (3, 1), (3, 3), (1, 3)]])
    rings = (np.asarray(square.exterior.coords)[:-1], np.asarray(square.interiors[0].coords)[:-1])
    sil = Silhouette(rings=rings, ring_polygon=np.array([0, 0]), ring_is_hole=np.array([False, True]),
                     area=float(square.area), method="alpha", alpha=1.0, geometry=square)
    scene = render.silhouette_scene(sil)
    image = np.asarray(render.scene_to_image(scene))
    frame = render.fit_frame(rings[0])
    (cx, cy), (ex, ey) = frame.to_canvas([[2.0, 2.0], [0.5, 2.0]]).round().astype(int)
    assert tuple(image[cy, cx]) == (255, 255, 255)  # the hole shows the background
    assert tuple(image[ey, ex]) != (255, 255, 255)


def test_triangulation_svg_has_one_group_per_class_with_every_triangle(stages):
    tri = stages["tri"]
    root = parse(render.triangulation_svg(tri))
    assert_inside_canvas(root)
    present = set(np.unique(tri.kinds).tolist())
    assert len(present) >= 2
    for k, name in enumerate(TRIANGLE_CLASS_NAMES):
        groups = elements(root, "path", name)
        assert len(groups) == (k in present)
        if groups:
            assert groups[0].get("d", "").count("M") == int(np.sum(tri.kinds == k))
    legend = [t.text or "" for t in elements(root, "text", "legend")]
    assert [s.split()[0] for s in legend] == list(TRIANGLE_CLASS_NAMES)


def test_chordal_axis_svg_branches_and_nodes(stages):
    tri, axis = stages["tri"], stages["axis"]
    root = parse(render.chordal_axis_svg(tri, axis))
    assert_inside_canvas(root)
    assert len(elements(root, "polyline", "spine")) == int(axis.spine.sum())
    assert len(elements(root, "polyline", "branch")) == int((~axis.spine).sum())
    assert len(elements(root, "circle", "leaf")) == int(np.sum(axis.node_degree == 1))
    assert len(elements(root, "circle", "junction")) == int(np.sum(axis.node_degree != 1))
    (faint,) = elements(root, "path", "triangulation")
    assert faint.get("d", "").count("M") == len(tri.triangles)
    spine = elements(root, "polyline", "spine")[0]
    assert len(NUMBER.findall(spine.get("points", ""))) == 2 * len(axis.branches[0])


def test_skeleton_svg_joints_bones_and_root(stages):
    mesh, proj, skel = stages["mesh"], stages["proj"], stages["skel"]
    root = parse(render.skeleton_svg(mesh, proj, skel))
    assert_inside_canvas(root)
    joints = elements(root, "circle", "joint")
    assert len(joints) == len(skel.names)
    (root_dot,) = elements(root, "circle", "root")
    assert len(elements(root, "polyline", "bone")) == len(skel.names) - 1
    assert {t.text for t in elements(root, "text", "joint-name")} == set(skel.names)
    frame = render.fit_frame(np.asarray(skel.positions)[:, :2])
    # The pelvis (root) lies at the image point of its world position, y flipped.
    cx, cy = float(root_dot.get("cx", "nan")), float(root_dot.get("cy", "nan"))
    lower = float(joints[skel.names.index("ankle_l")].get("cy", "nan"))
    upper = float(joints[skel.names.index("head")].get("cy", "nan"))
    assert lower > cy > upper
    assert frame.scale > 0 and abs(cx - float(root.get("width", "0")) / 2) < 2.0


def test_decomposition_svg_one_region_per_label(stages):
    mesh, proj, skel = stages["mesh"], stages["proj"], stages["skel"]
    root = parse(render.decomposition_svg(mesh, proj, skel.vertex_joint))
    assert_inside_canvas(root)
    drawn = {c for e in elements(root, "path", "segment") for c in e.get("class", "").split()
             if c.startswith("s") and c[1:].isdigit()}
    counts = np.bincount(skel.vertex_joint)
    big = {f"s{j}" for j in np.flatnonzero(counts >= 20)}
    assert big <= drawn <= {f"s{j}" for j in np.flatnonzero(counts)}
    area = sum(path_polygon(e.get("d", "")).area for e in elements(root, "path", "segment"))
    frame = render.fit_frame(render._region_bounds(render.mesh_regions(mesh, proj)))
    assert area / frame.scale**2 == pytest.approx(proj.area, rel=AREA_TOLERANCE)


def test_decomposition_rejects_labels_of_the_wrong_length(stages):
    with pytest.raises(ValueError, match=r"shape \(\d+,\)"):
        render.decomposition_svg(stages["mesh"], stages["proj"], np.zeros(3, np.int64))


def test_painter_order_draws_the_nearer_segment_on_top():
    # Two overlapping open squares: label 0 at depth 1 (near), label 1 at depth 0 (far).
    quad = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], np.float64)
    v = np.concatenate([np.c_[quad, np.ones(4)], np.c_[quad + 1.0, np.zeros(4)]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], np.int64)
    mesh = Mesh(vertices=v, faces=faces, normals=np.zeros_like(v), uv=None, color=None,
                component=np.zeros(8, np.int64), rig_mask=np.ones(8, bool), up=np.array([0, 1.0, 0]))
    proj = Projection(basis=np.eye(3), points=v[:, :2], depth=v[:, 2], area=7.0, pca_area=7.0)
    scene = render.decomposition_scene(mesh, proj, np.array([0] * 4 + [1] * 4))
    image = np.asarray(render.scene_to_image(scene)).astype(int)
    frame = render.fit_frame([[0.0, 0.0], [3.0, 3.0]])
    (x, y), = frame.to_canvas([[1.6, 1.6]]).round().astype(int)
    near = np.array(Image.new("RGB", (1, 1), render.palette(0)).getpixel((0, 0)))
    assert np.abs(image[y, x] - near).max() <= 2


@pytest.mark.parametrize("shape", ["ellipsoid", "capsule", "sphere", "box"])
def test_body_outline_is_the_shadow_of_the_shape(shape, stages):
    body = next(b for b in stages["doll"].bodies if b.shape == shape)
    outline = render.body_outline(body, stages["proj"])
    # Dense sample of the shape's surface in world space, projected on (x, y).
    rng = np.random.default_rng(7)
    s = rng.normal(size=(40000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    size = np.asarray(body.size)
    if shape in ("sphere", "ellipsoid"):
        local = s * (size if shape == "ellipsoid" else size[0])
    elif shape == "capsule":
        local = s * size[0] + np.where(s[:, 1:2] > 0, 1.0, -1.0) * np.array([0, size[1], 0])
    else:
        local = np.sign(s) * size
    world = Rotation.from_quat(body.rotation).apply(local) + body.position
    hull = ConvexHull(world[:, :2])
    assert shapely.Polygon(outline).area == pytest.approx(hull.volume, rel=OUTLINE_TOLERANCE)
    # Every sampled point lies inside the outline (up to the polygon's chord error).
    inside = shapely.contains_xy(shapely.Polygon(outline).buffer(2e-3 * size.max()),
                                 world[:, 0], world[:, 1])
    assert inside.all()


def test_body_outline_rejects_unknown_shape(stages):
    body = make_body("x", "cone", [1.0], [0, 0, 0], np.array([0, 0, 0, 1.0]))
    with pytest.raises(ValueError, match="cone"):
        render.body_outline(body, stages["proj"])


def test_bodies_svg_one_outline_per_body(stages):
    mesh, proj, doll = stages["mesh"], stages["proj"], stages["doll"]
    root = parse(render.bodies_svg(mesh, proj, doll))
    assert_inside_canvas(root)
    bodies = elements(root, "path", "body")
    assert [e.get("class", "").split()[1] for e in bodies] == [b.shape for b in doll.bodies]
    assert len(elements(root, "path", "mesh")) == 1


def test_png_matches_svg_size_and_shows_the_mesh(stages):
    mesh, proj, skel = stages["mesh"], stages["proj"], stages["skel"]
    scene = render.skeleton_scene(mesh, proj, skel)
    image = Image.open(io.BytesIO(render.scene_to_png(scene)))
    assert image.size == (scene.width, scene.height)
    pixels = np.asarray(image.convert("RGB")).astype(int)
    grey = np.array(Image.new("RGB", (1, 1), render.MESH_FILL).getpixel((0, 0)))
    mesh_pixels = int(np.sum(np.abs(pixels - grey).max(axis=2) <= 3))
    frame = render.fit_frame(render._region_bounds(render.mesh_regions(mesh, proj)))
    expected = proj.area * frame.scale**2
    # Bones, joints and names cover part of the mesh; the rest is mesh grey.
    assert 0.6 * expected < mesh_pixels < 1.02 * expected


def test_rendering_is_deterministic(stages):
    mesh, proj, skel, doll = stages["mesh"], stages["proj"], stages["skel"], stages["doll"]
    assert render.decomposition_svg(mesh, proj, skel.vertex_joint) == render.decomposition_svg(
        mesh, proj, skel.vertex_joint)
    scene = render.bodies_scene(mesh, proj, doll)
    assert render.scene_to_png(scene) == render.scene_to_png(render.bodies_scene(mesh, proj, doll))


def test_large_mesh_svg_stays_small():
    sample = samples.make("humanoid", segments=80)
    mesh = samples.to_mesh(sample)
    proj = identity_projection(mesh)
    svg = render.decomposition_svg(mesh, proj, samples.true_skeleton(sample).vertex_joint)
    assert len(svg) < 200_000
    assert len(mesh.faces) > 20_000
    parse(svg)


def test_inconsistent_winding_still_draws_the_whole_projection(stages):
    mesh, proj = stages["mesh"], stages["proj"]
    faces = np.array(mesh.faces)
    faces[::2] = faces[::2, ::-1]  # a closed surface whose winding no longer agrees
    flipped = Mesh(vertices=mesh.vertices, faces=faces, normals=mesh.normals, uv=None, color=None,
                   component=mesh.component, rig_mask=mesh.rig_mask, up=mesh.up, watertight=True)
    for m in (mesh, flipped):
        (region,) = render.mesh_regions(m, proj)
        assert region.geometry.area == pytest.approx(proj.area, rel=AREA_TOLERANCE)


def test_decomposition_tags_regions_with_names(stages):
    mesh, proj, skel = stages["mesh"], stages["proj"], stages["skel"]
    scene = render.decomposition_scene(mesh, proj, skel.vertex_joint, names=skel.names)
    tags = {i.text for i in scene.items if isinstance(i, render.Label) and i.role == "segment-label"}
    drivers = {skel.names[j] for j in np.unique(skel.vertex_joint)}
    assert tags <= drivers and len(tags) >= len(drivers) - 2


def test_render_all_draws_every_stage_of_a_real_run(tmp_path):
    from autoragdoll.pipeline.orchestrator import run_pipeline

    result = run_pipeline(samples.to_mesh(samples.make("humanoid", segments=16)))
    written = render.render_all(result, tmp_path, png=True)
    stems = ["silhouette", "triangulation", "chordal_axis", "skeleton", "decomposition",
             "joint_segments", "bodies"]
    assert written == [tmp_path / f"{s}.{ext}" for s in stems for ext in ("svg", "png")]
    for stem in stems:
        root = parse((tmp_path / f"{stem}.svg").read_text(encoding="utf-8"))
        assert_inside_canvas(root)
        image = Image.open(tmp_path / f"{stem}.png")
        assert image.size == (int(root.get("width", "0")), int(root.get("height", "0")))
        assert np.asarray(image.convert("L")).min() < 128  # something dark was drawn
    skel, doll = result.skeleton, result.ragdoll
    assert doll is not None
    root = parse((tmp_path / "skeleton.svg").read_text(encoding="utf-8"))
    assert len(elements(root, "circle", "joint")) == len(skel.names)
    root = parse((tmp_path / "bodies.svg").read_text(encoding="utf-8"))
    assert len(elements(root, "path", "body")) == len(doll.bodies)
    root = parse((tmp_path / "chordal_axis.svg").read_text(encoding="utf-8"))
    assert len(elements(root, "polyline")) == len(result.axis.branches)
    again = render.skeleton_svg(result.mesh, result.projection, skel)
    assert again == (tmp_path / "skeleton.svg").read_text(encoding="utf-8")


def test_silhouette_ring_points_are_capped_evenly():
    t = np.linspace(0.0, 2.0 * np.pi, 3 * render.MAX_RING_POINTS, endpoint=False)
    ring = np.stack([np.cos(t), np.sin(t)], axis=1)
    disc = shapely.Polygon(ring)
    sil = Silhouette(rings=(ring,), ring_polygon=np.array([0]), ring_is_hole=np.array([False]),
                     area=float(disc.area), method="contour", alpha=0.0, geometry=disc)
    dots = [i for i in render.silhouette_scene(sil).items if isinstance(i, render.Dot)]
    assert len(dots) == render.MAX_RING_POINTS
    angles = np.sort(np.arctan2(*np.array([d.center for d in dots]).T[::-1]))
    assert np.diff(angles).max() < 3.0 * (2.0 * np.pi / render.MAX_RING_POINTS)
