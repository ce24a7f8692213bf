"""The quadruped template on hand-made lifted axes (a compact body whose one junction holds
all four legs, a split leg's copy that is one foot too many) and its facing."""

from __future__ import annotations

import numpy as np
import trimesh

from autoragdoll.pipeline import quadruped_template
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import CurveSkeleton, Mesh
from autoragdoll.pipeline.samples import Sample, to_mesh
from tests.pipeline.test_short_legs import _capsule

Point = tuple[float, float, float]


def _body() -> Mesh:
    """A sheep-like blob: a body 1.2 long around y = 0.8, four legs, a neck and head at +X."""
    parts = [_capsule((-0.55, 0.8, 0.0), (0.45, 0.8, 0.0), 0.35),
             *(_capsule((x, 0.6, z), (x, 0.06, z), 0.07) for x in (-0.55, 0.4) for z in (-0.2, 0.2)),
             _capsule((0.5, 0.9, 0.0), (1.0, 1.4, 0.0), 0.12)]
    tm = trimesh.boolean.union(parts, engine="manifold")
    return to_mesh(Sample(mesh=tm, joints={}, parents={}, kind="quadruped"))


def _curve(paths: list[list[Point]], copies: tuple[tuple[int, int], ...] = ()) -> CurveSkeleton:
    """A lifted axis of straight polylines; each path runs from one node to another, named by
    the index of its end points in the order they first appear."""
    nodes: list[Point] = []
    ends = []
    for path in paths:
        for p in (path[0], path[-1]):
            if p not in nodes:
                nodes.append(p)
        ends.append((nodes.index(path[0]), nodes.index(path[-1])))
    branches = tuple(np.array([a + t * (np.subtract(b, a)) for a, b in zip(p[:-1], p[1:], strict=True)
                               for t in np.linspace(0, 1, 8, endpoint=False)] + [p[-1]], float)
                     for p in paths)
    return CurveSkeleton(nodes=np.array(nodes, float), branches=branches,
                         branch_nodes=np.array(ends, np.int64),
                         branch_radius=tuple(np.full(len(b), 0.1) for b in branches),
                         method="raycast", node_copies=copies)


JUNCTION: Point = (0.4, 0.7, 0.0)


def _leg(x: float, z: float, via: list[Point] | None = None) -> list[Point]:
    return [JUNCTION, *(via or []), (x, 0.7, z), (x, 0.06, z)]


def test_one_junction_holding_all_four_legs_still_gives_a_body() -> None:
    """A sheep's side view: the hind legs' axis runs along the back into the front legs'
    junction, so both pairs meet the body at one node. The pairs' feet then tell the body's
    ends: the pelvis over the hind feet, the chest over the front ones, the head in front."""
    back: list[Point] = [(-0.2, 0.85, 0.0)]
    curve = _curve([_leg(0.4, 0.2), _leg(0.4, -0.2), _leg(-0.55, 0.2, back), _leg(-0.55, -0.2, back),
                    [JUNCTION, (0.8, 1.2, 0.0), (1.05, 1.45, 0.0)]])
    tpl = quadruped_template.build(_body(), curve)
    assert tpl is not None
    pos = dict(zip(tpl.bones, tpl.positions, strict=True))
    assert tpl.forward @ np.array([1.0, 0.0, 0.0]) > 0.99
    assert pos["pelvis"][0] < -0.4 and pos["chest"][0] > 0.3  # over each pair's feet
    assert pos["head"][0] > pos["chest"][0]
    for where, x in (("front", 0.4), ("hind", -0.55)):
        for side, z in (("left", -0.2), ("right", 0.2)):  # left is up x forward: -Z
            assert np.allclose(pos[f"{where}_{side}_toe"][[0, 2]], (x, z), atol=0.02)


def test_a_split_legs_copy_that_makes_a_fifth_foot_is_left_out() -> None:
    """Lifting split one hind leg into two where its twin already has a leaf of its own:
    five feet, of which the copy is the extra one; the four that pair up are the legs."""
    body: list[Point] = [(-0.55, 0.75, 0.0)]
    hind = [body[0], (-0.55, 0.7, 0.2), (-0.55, 0.06, 0.2)]
    hind_far = [body[0], (-0.55, 0.7, -0.2), (-0.55, 0.06, -0.2)]
    copy_of_far = [body[0], (-0.5, 0.7, -0.2), (-0.55, 0.06, -0.2001)]
    paths = [[JUNCTION, body[0]], _leg(0.4, 0.2), _leg(0.4, -0.2), hind, hind_far, copy_of_far,
             [JUNCTION, (0.8, 1.2, 0.0), (1.05, 1.45, 0.0)]]
    nodes = _curve(paths).nodes
    copy, far = (int(np.flatnonzero(np.all(nodes == p, axis=1))[0])
                 for p in (copy_of_far[-1], hind_far[-1]))
    curve = _curve(paths, copies=((copy, far),))
    tpl = quadruped_template.build(_body(), curve)
    assert tpl is not None
    pos = dict(zip(tpl.bones, tpl.positions, strict=True))
    assert {n for n in tpl.bones if n.endswith("_toe")} == {
        f"{w}_{s}_toe" for w in ("front", "hind") for s in ("left", "right")}
    assert pos["front_left_toe"][0] > 0.3 and pos["hind_left_toe"][0] < -0.4


def test_a_thin_tail_standing_above_the_head_does_not_turn_the_animal_round() -> None:
    """A pig: its big head hangs low at +X and its thin tail curls up above its back. The
    highest leaf is the tail's, but the head's end is much the thicker, so the front is +X."""
    body = _capsule((-0.5, 0.75, 0.0), (0.5, 0.75, 0.0), 0.3)
    legs = [_capsule((x, 0.5, z), (x, 0.08, z), 0.08) for x in (-0.45, 0.45) for z in (-0.18, 0.18)]
    head = trimesh.creation.icosphere(subdivisions=3, radius=0.28).apply_translation((0.95, 0.7, 0.0))
    tail = [_capsule((-0.75, 0.85, 0.0), (-0.9, 1.15, 0.0), 0.035),
            _capsule((-0.9, 1.15, 0.0), (-0.8, 1.35, 0.0), 0.035)]
    pig = trimesh.boolean.union([body, *legs, head, *tail], engine="manifold")
    res = run_pipeline(MeshSource(pig.export(file_type="glb"), "glb"),
                       PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "quadruped", res.diagnostics["skeleton"]["classification"]
    assert skel.forward is not None and skel.forward @ np.array([1.0, 0.0, 0.0]) > 0.95
    pos = {role: skel.positions[skel.names.index(name)] for role, name in skel.quadruped.items()}
    assert pos["head"][0] > 0.6 and pos["front_left_foot"][0] > pos["hind_left_foot"][0]
    assert pos["front_left_foot"][2] < 0 < pos["front_right_foot"][2]  # left is up x forward


def test_the_body_joints_sit_midway_between_the_legs() -> None:
    """The lifted body path runs along one flank (z = 0.12, over the right legs): the pelvis,
    spine and chest still sit on the mid-plane between the left and right legs (z = 0)."""
    side = 0.12
    junction: Point = (0.4, 0.7, side)
    hip: Point = (-0.55, 0.75, side)
    legs = [[junction, (0.4, 0.7, z), (0.4, 0.06, z)] for z in (0.2, -0.2)]
    legs += [[hip, (-0.55, 0.7, z), (-0.55, 0.06, z)] for z in (0.2, -0.2)]
    curve = _curve([[junction, hip], *legs, [junction, (0.8, 1.2, 0.0), (1.05, 1.45, 0.0)]])
    tpl = quadruped_template.build(_body(), curve)
    assert tpl is not None
    pos = dict(zip(tpl.bones, tpl.positions, strict=True))
    for joint in ("pelvis", "spine", "chest"):
        assert abs(pos[joint][2]) < 0.02, (joint, pos[joint])
    assert pos["front_left_upper"][2] < -0.15 and pos["front_right_upper"][2] > 0.15
