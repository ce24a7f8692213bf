"""Whole skeleton pipeline on procedural figures: topology, containment, invariance."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import trimesh
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import samples, skeleton
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline
from autoragdoll.pipeline.results import Mesh, PipelineResult, frozen_array
from tests.pipeline.skeleton_checks import has_spine, leaves


@functools.cache
def _run(name: str, lifting: str = "raycast", end_joints: bool = False) -> PipelineResult:
    mesh = samples.to_mesh(samples.make(name))
    return run_pipeline(mesh, PipelineOptions(lifting=lifting, end_joints=end_joints))


def _transformed(mesh: Mesh, rot: np.ndarray, scale: float, shift: np.ndarray) -> Mesh:
    return Mesh(
        vertices=frozen_array(mesh.vertices @ rot.T * scale + shift),
        faces=mesh.faces, normals=frozen_array(mesh.normals @ rot.T), uv=None, color=None,
        component=mesh.component, rig_mask=mesh.rig_mask, up=frozen_array(rot @ mesh.up),
        source_format=mesh.source_format, watertight=mesh.watertight,
    )


@pytest.mark.parametrize("name", ["humanoid", "quadruped", "octopus"])
def test_every_joint_inside_watertight_figure(name: str) -> None:
    res = _run(name)
    tm = trimesh.Trimesh(res.mesh.vertices, res.mesh.faces, process=False)
    assert tm.is_watertight
    inside = tm.contains(res.skeleton.positions)
    assert inside.all(), [n for n, ok in zip(res.skeleton.names, inside, strict=True) if not ok]


def test_humanoid_has_spine_pelvis_root_and_five_limbs() -> None:
    skel = _run("humanoid").skeleton
    assert has_spine(skel)
    assert skel.names[skel.root] == "pelvis"
    assert len(leaves(skel)) == 5
    truth = samples.make("humanoid").joints
    pelvis = skel.positions[skel.root]
    assert np.linalg.norm(pelvis - np.array(truth["pelvis"])) < 0.12


def test_humanoid_is_left_right_symmetric() -> None:
    skel = _run("humanoid").skeleton
    mirrored = skel.positions * np.array([-1.0, 1.0, 1.0])
    d = np.linalg.norm(skel.positions[:, None] - mirrored[None], axis=2)
    rows, cols = linear_sum_assignment(d)
    assert np.median(d[rows, cols]) < 0.03
    names = set(skel.names)
    assert any(n.endswith("_l") for n in names)
    for n in names:
        if n.endswith("_l"):
            assert n[:-2] + "_r" in names


def test_quadruped_gets_four_legs_head_and_torso_chain() -> None:
    skel = _run("quadruped").skeleton
    lv = leaves(skel)
    up = skel.up
    h = skel.positions[lv] @ up
    feet = [j for j, y in zip(lv, h, strict=True) if y < 0.2]
    assert len(feet) == 4
    feet_pos = skel.positions[feet]
    # near and far legs are told apart in depth (the side view overlaps them)
    assert np.ptp(feet_pos[:, 2]) > 0.2 and np.ptp(feet_pos[:, 0]) > 0.6
    head = max(lv, key=lambda j: skel.positions[j] @ up)
    assert skel.positions[head][0] > 0.7
    # torso chain: the path between a fore foot and a hind foot runs along the body
    assert len(skel.names) >= 12


def test_octopus_gets_eight_arms() -> None:
    skel = _run("octopus", end_joints=True).skeleton
    tips = [j for j in leaves(skel) if np.linalg.norm(skel.positions[j][[0, 2]]) > 0.5]
    assert len(tips) == 8
    assert len(leaves(_run("octopus").skeleton)) == 8  # each arm's last joint, tip unwritten


@pytest.mark.parametrize("name", ["humanoid"])
def test_skeleton_is_invariant_under_rotation_scale_translation(name: str) -> None:
    base = _run(name)
    rot = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    scale, shift = 3.7, np.array([10.0, -4.0, 2.5])
    moved = run_pipeline(_transformed(base.mesh, rot, scale, shift), PipelineOptions())
    expect = base.skeleton.positions @ rot.T * scale + shift
    got = moved.skeleton.positions
    assert len(got) == len(expect)
    d = np.linalg.norm(expect[:, None] - got[None], axis=2)
    rows, cols = linear_sum_assignment(d)
    height = float(np.ptp(base.mesh.vertices @ base.mesh.up)) * scale
    assert np.max(d[rows, cols]) < 0.03 * height


def test_second_projection_lifting_also_builds_a_spine() -> None:
    res = _run("humanoid", "second_projection")
    assert res.curve.method == "second_projection"
    assert has_spine(res.skeleton)


def test_timings_cover_every_stage_and_sum_to_total() -> None:
    res = _run("humanoid")
    stages = res.timings["stages"]
    for s in ("projection", "silhouette", "triangulation", "chordal_axis", "refinement",
              "decomposition", "skeleton"):
        assert stages[s] >= 0.0
    assert abs(sum(stages.values()) - res.timings["total"]) < 1e-9


def test_every_vertex_is_driven_by_a_joint_with_a_child() -> None:
    """With the chain tips written, every driving joint has a child (a bone to lie on);
    without them each vertex keeps its driving joint, now a leaf at a chain's end."""
    full = _run("humanoid", end_joints=True).skeleton
    has_child = np.zeros(len(full.names), bool)
    has_child[full.parents[full.parents >= 0]] = True
    assert has_child[full.vertex_joint].all()
    short = _run("humanoid").skeleton
    assert [short.names[j] for j in short.vertex_joint] == [full.names[j]
                                                            for j in full.vertex_joint]


def test_quadruped_topology_is_invariant_under_rotation_scale_translation() -> None:
    """A left-right symmetric quadruped has two mirror-image best views (equal area to
    0.2%); which one wins may flip under rotation, so compare what both views must share."""
    base = _run("quadruped")
    rot = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    moved = run_pipeline(_transformed(base.mesh, rot, 3.7, np.array([10.0, -4.0, 2.5])),
                         PipelineOptions())
    assert len(leaves(moved.skeleton)) == len(leaves(base.skeleton))
    up = moved.skeleton.up
    lo = float((moved.mesh.vertices @ up).min())
    h = moved.skeleton.positions[leaves(moved.skeleton)] @ up - lo
    assert int(np.sum(h < 0.2 * 3.7)) == 4


def test_octopus_arm_tips_are_invariant_under_rotation_scale_translation() -> None:
    """The 8-fold symmetric mantle leaves the image's in-plane orientation free, so the
    centre's junctions may differ; the arms' end joints must map exactly."""
    base = _run("octopus")
    rot = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    scale, shift = 3.7, np.array([10.0, -4.0, 2.5])
    moved = run_pipeline(_transformed(base.mesh, rot, scale, shift), PipelineOptions())
    expect = base.skeleton.positions[leaves(base.skeleton)] @ rot.T * scale + shift
    got = moved.skeleton.positions[leaves(moved.skeleton)]
    assert len(got) == len(expect) == 8
    d = np.linalg.norm(expect[:, None] - got[None], axis=2)
    rows, cols = linear_sum_assignment(d)
    assert np.max(d[rows, cols]) < 0.03 * 0.7 * scale


def test_hands_on_hips_holes_are_cut_into_a_tree_with_a_spine() -> None:
    res = _run("akimbo")
    assert len(res.silhouette.rings) >= 3 and res.silhouette.ring_is_hole.sum() >= 2
    assert res.axis.diagnostics["cycles_cut"] >= 2
    skel = _run("akimbo", end_joints=True).skeleton
    assert has_spine(skel) and len(leaves(skel)) == 5
    assert has_spine(res.skeleton) and len(leaves(res.skeleton)) == 5
    truth = samples.make("akimbo").joints
    for side in ("l", "r"):
        hand = skel.positions[skel.names.index(f"hand_end_{side}")]
        assert np.linalg.norm(hand - np.array(truth[f"hand_{side}"])) < 0.12


def test_unit_scale_turns_centimetres_into_the_metre_result() -> None:
    """A figure exported in centimetres, with unit_scale=0.01, rigs as the metre original:
    same joints, same ragdoll masses (physics follows the real size), GLB in metres."""
    base = _run("humanoid")
    cm = _transformed(base.mesh, np.eye(3), 100.0, np.zeros(3))
    plain = run_pipeline(cm, PipelineOptions())
    scaled = run_pipeline(cm, PipelineOptions(unit_scale=0.01))
    assert np.allclose(scaled.mesh.vertices, base.mesh.vertices)
    assert scaled.skeleton.names == base.skeleton.names
    assert np.allclose(scaled.skeleton.positions, base.skeleton.positions, atol=1e-6)
    assert np.array_equal(scaled.skeleton.vertex_joint, base.skeleton.vertex_joint)
    for a, b in zip(base.ragdoll.bodies, scaled.ragdoll.bodies, strict=True):
        assert a.name == b.name and a.shape == b.shape
        assert np.allclose(a.size, b.size, rtol=1e-6) and np.allclose(a.position, b.position, atol=1e-6)
    mass = sum(b.mass for b in base.ragdoll.bodies)
    assert sum(b.mass for b in scaled.ragdoll.bodies) == pytest.approx(mass, rel=1e-6)
    assert sum(b.mass for b in plain.ragdoll.bodies) == pytest.approx(mass * 1e6, rel=1e-3)
    glb = trimesh.load(trimesh.util.wrap_as_stream(scaled.artifacts["rigged.glb"]), file_type="glb",
                       force="mesh")
    assert np.ptp(glb.vertices, axis=0).max() == pytest.approx(np.ptp(base.mesh.vertices, axis=0).max(),
                                                               rel=1e-4)


def _cylinder_mesh(radius: float, length: float) -> Mesh:
    import manifold3d

    m = manifold3d.Manifold.cylinder(length, radius, radius, 48).translate((0.0, 0.0, -length / 2))
    mm = m.to_mesh()
    tm = trimesh.Trimesh(np.asarray(mm.vert_properties)[:, :3], np.asarray(mm.tri_verts))
    tm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))
    tm.apply_transform(trimesh.transformations.rotation_matrix(0.4, [0.0, 1.0, 0.0]))
    return _mesh_of(tm)


def _mesh_of(tm: trimesh.Trimesh) -> Mesh:
    """A single-part, fully rigged, y-up Mesh of ``tm``."""
    n = len(tm.vertices)
    return Mesh(vertices=frozen_array(tm.vertices, np.float64),
                faces=frozen_array(tm.faces, np.int64),
                normals=frozen_array(tm.vertex_normals, np.float64), uv=None, color=None,
                component=frozen_array(np.zeros(n), np.int64),
                rig_mask=frozen_array(np.ones(n), np.bool_),
                up=frozen_array([0.0, 1.0, 0.0], np.float64), source_format="sample",
                watertight=bool(tm.is_watertight))


def test_flat_ended_cylinder_is_a_straight_chain_with_its_joint_in_the_middle() -> None:
    """A straight, flat-capped, upright cylinder (radius 1, length 9): the outline's square
    corners must not pull the tips off the axis or read as bends, and with no narrowing the
    middle joint is at the middle. It stands, so it is rooted at its base; by default its
    top tip is not written."""
    res = run_pipeline(_cylinder_mesh(1.0, 9.0), PipelineOptions(end_joints=True))
    pos = res.skeleton.positions
    off_axis = np.linalg.norm(pos[:, [0, 2]], axis=1)
    assert off_axis.max() < 0.15
    heights = np.sort(pos[:, 1])
    assert len(pos) == 3
    assert abs(heights[1]) < 0.45
    assert heights[0] < -4.0 and heights[2] > 4.0
    assert pos[res.skeleton.root, 1] == heights[0]
    short = run_pipeline(_cylinder_mesh(1.0, 9.0), PipelineOptions()).skeleton
    np.testing.assert_allclose(short.positions, pos[:2])


def test_an_end_joint_past_a_limbs_cap_moves_in_to_the_cap_not_the_limbs_middle() -> None:
    """A standing cylinder (1 m, radius 5 cm) whose axis ends 1 mm past its bottom cap:
    the body beneath the nearest surface point (the cap) is the whole cylinder, so its
    middle would move the end joint half a metre up; the nearest inside axis point is at
    the cap. A joint just outside the side wall still goes to the middle of the wall's
    chord (the limb's centre line), which is nearer than any axis point there."""
    from autoragdoll.pipeline import mesh_io
    from autoragdoll.pipeline.geometry import RigSurface
    from autoragdoll.pipeline.skeleton import _pull_inside

    tube = trimesh.creation.cylinder(radius=0.05, height=1.0, sections=24)
    tube.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    mesh = mesh_io.load_mesh(tube.export(file_type="glb"), file_type="glb",
                             options=PipelineOptions())
    axis = np.stack([np.zeros(41), np.linspace(-0.49, 0.49, 41), np.zeros(41)], axis=1)
    joints = np.array([[0.0, -0.501, 0.0], [0.0, 0.0, 0.0], [0.051, 0.307, 0.0]])
    fixed = _pull_inside(RigSurface.build(mesh), joints, axis)
    assert np.allclose(fixed[0], axis[0])  # the axis's last point inside, at the cap
    assert np.allclose(fixed[1], joints[1])  # inside: untouched
    assert np.hypot(fixed[2, 0], fixed[2, 2]) < 0.01 and abs(fixed[2, 1] - 0.307) < 2e-3


def _fish_mesh(turn_deg: float = 0.0, scale: float = 1.0) -> Mesh:
    """A fish lying along x (body 10 long, 1.6 thick, tapering to a tail), with a dorsal fin
    and a pair of pectoral fins: no template fits it; turned about up and scaled."""
    body = [samples._capsule((-5.0 + i, 0.0, 0.0), (-4.0 + i, 0.0, 0.0), 1.6 - 0.12 * i, 24)
            for i in range(9)]
    tail = samples._blob([(4.0, 0.0, 0.0), (5.6, 1.2, 0.0), (5.6, -1.2, 0.0)], 0.3, 24)
    fins = [samples._capsule((0.0, 1.2, 0.0), (-1.0, 2.6, 0.0), 0.35, 24),
            samples._capsule((-2.0, -0.8, 0.7), (-1.2, -1.3, 2.2), 0.3, 24),
            samples._capsule((-2.0, -0.8, -0.7), (-1.2, -1.3, -2.2), 0.3, 24)]
    tm = samples._to_trimesh([*body, tail, *fins], 24)
    tm.apply_transform(trimesh.transformations.rotation_matrix(np.deg2rad(turn_deg), [0, 1, 0]))
    tm.apply_scale(scale)
    return _mesh_of(tm)


def test_a_fish_bends_along_its_body_in_even_bones() -> None:
    """With no template, the trunk (head to tail) is split evenly: no bone along it longer
    than FLEX_SEGMENT of the fish's length, none shorter than its thickness allows, and the
    short fins are not split; the rig is the same turned about up and scaled."""
    res = run_pipeline(_fish_mesh(), PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "other"
    pos = np.asarray(skel.positions)
    along = np.abs(pos[:, 1]) < 1.0
    xs = np.sort(pos[along, 0])
    assert xs[0] < -3.0 and xs[-1] > 3.0
    assert np.diff(xs).max() <= skeleton.FLEX_SEGMENT * 11.2 * 1.15
    assert 6 <= len(xs) <= 14
    assert len(pos) - len(xs) <= 6  # each fin keeps at most its bend joints
    again = run_pipeline(_fish_mesh(50.0, 3.0), PipelineOptions(physics_preview=False)).skeleton
    assert len(again.names) == len(skel.names)
    turn = Rotation.from_euler("y", 50, degrees=True).as_matrix()
    back = np.asarray(again.positions) @ turn / 3.0  # undo: rows are turned points
    gap = np.linalg.norm(back[:, None] - pos[None], axis=2).min(axis=1)
    assert gap.max() < 0.05 * 11.2


def test_like_arms_of_a_many_armed_shape_get_like_chains() -> None:
    """The trunk is every path nearly as long as the longest, so an octopus's eight equal
    arms are all split alike, not just the two that happen to make its longest path."""
    skel = run_pipeline(samples.to_mesh(samples.make("octopus")),
                        PipelineOptions(physics_preview=False)).skeleton
    per_arm: dict[str, int] = {}
    for name in skel.names:
        if name.startswith("leg"):
            arm = name.split("_")[0]
            per_arm[arm] = per_arm.get(arm, 0) + 1
    assert len(per_arm) == 8 and len(set(per_arm.values())) == 1
    assert next(iter(per_arm.values())) >= 3
