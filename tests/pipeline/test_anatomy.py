"""Body plan, biped template, facing and bone names on procedural figures (geometry only)."""

from __future__ import annotations

import functools
import io
import itertools
import json
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np
import pygltflib
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import biped_template, quadruped_template, samples
from autoragdoll.pipeline.biped_template import REQUIRED
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import Mesh, PipelineResult, frozen_array
from tests.pipeline.skeleton_checks import torso_shares


@functools.cache
def _run(name: str, bone_names: str = "standard", end_joints: bool = False) -> PipelineResult:
    return run_pipeline(samples.to_mesh(samples.make(name)),
                        PipelineOptions(bone_names=bone_names, end_joints=end_joints))


def _moved(mesh: Mesh, rot: np.ndarray, scale: float) -> Mesh:
    return Mesh(
        vertices=frozen_array(mesh.vertices @ rot.T * scale + np.array([0.3, -2.0, 5.0])),
        faces=mesh.faces, normals=frozen_array(mesh.normals @ rot.T), uv=None, color=None,
        component=mesh.component, rig_mask=mesh.rig_mask, up=frozen_array(rot @ mesh.up),
        source_format=mesh.source_format, watertight=mesh.watertight,
    )


def _joint(res: PipelineResult, bone: str) -> np.ndarray:
    skel = res.skeleton
    return np.asarray(skel.positions[skel.names.index(skel.humanoid[bone])])


@pytest.mark.parametrize(("name", "kind"), [("humanoid", "biped"), ("akimbo", "biped"),
                                            ("quadruped", "quadruped"), ("octopus", "other")])
def test_classification_with_evidence(name: str, kind: str) -> None:
    skel = _run(name).skeleton
    assert skel.classification == kind
    ev = skel.diagnostics["classification"]
    assert ev["kind"] == kind
    assert {"limbs", "limb_lengths", "upright_ratio", "ground_contacts"} <= set(ev)
    if kind == "biped":
        assert ev["ground_contacts"] == 2 and ev["limbs"] >= 5 - 1
    if kind == "quadruped":
        assert ev["ground_contacts"] == 4 and ev["upright_ratio"] < 1.0


def test_biped_has_every_required_vrm_bone_in_a_valid_hierarchy() -> None:
    skel = _run("humanoid").skeleton
    assert set(REQUIRED) <= set(skel.humanoid)
    assert {"chest", "neck", "leftShoulder", "rightShoulder", "leftToes", "rightToes"} <= set(skel.humanoid)
    index = {n: i for i, n in enumerate(skel.names)}

    def ancestors(bone: str) -> set[str]:
        out, j = set(), int(skel.parents[index[skel.humanoid[bone]]])
        while j >= 0:
            out.add(skel.names[j])
            j = int(skel.parents[j])
        return out

    h = skel.humanoid
    for chain in (["hips", "spine", "chest", "neck", "head"],
                  ["hips", "leftUpperLeg", "leftLowerLeg", "leftFoot", "leftToes"],
                  ["chest", "rightShoulder", "rightUpperArm", "rightLowerArm", "rightHand"]):
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            assert h[a] in ancestors(b), (a, b)


def test_biped_joints_sit_at_the_figures_anatomy() -> None:
    """Elbows, knees, wrists, ankles, hips and shoulders near the sample's true joints."""
    res = _run("humanoid")
    truth = samples.make("humanoid").joints
    pairs = {"leftUpperArm": "shoulder_l", "leftLowerArm": "elbow_l", "leftHand": "wrist_l",
             "rightLowerArm": "elbow_r", "leftUpperLeg": "hip_l", "leftLowerLeg": "knee_l",
             "leftFoot": "ankle_l", "rightLowerLeg": "knee_r", "rightFoot": "ankle_r",
             "neck": "neck"}
    errs = {b: float(np.linalg.norm(_joint(res, b) - np.array(truth[t]))) for b, t in pairs.items()}
    assert max(errs.values()) < 0.1, errs  # 1.75 m figure: within 10 cm
    assert float(np.mean(list(errs.values()))) < 0.05, errs
    # the torso's joints stand where artists' rigs put them, as shares of the way up from
    # the hip joints to the neck: the hips a little above the thighs, the chest at the middle
    shares = torso_shares(res.skeleton)
    for bone, want in (("hips", 0.1), ("spine", 0.3), ("chest", 0.5)):
        assert abs(shares[bone] - want) < 0.05, shares


def test_hip_joints_rise_from_the_crotch_into_the_pelvis() -> None:
    """The axis's legs part at the crotch; the hip joints sit inside the pelvis above it, at
    the sample's true hips (0.90 m; the crotch is about 0.85 m), with the pelvis joint
    between them, never below."""
    res = _run("humanoid")
    truth = samples.make("humanoid").joints
    for bone, joint in (("leftUpperLeg", "hip_l"), ("rightUpperLeg", "hip_r")):
        assert np.linalg.norm(_joint(res, bone) - np.array(truth[joint])) < 0.02, bone
    assert _joint(res, "hips")[1] >= _joint(res, "leftUpperLeg")[1] - 1e-9


def _crotch_of(*extra: trimesh.Trimesh) -> float | None:
    """The crotch height found between two box legs (x = +-0.11) under a box torso whose
    underside is at 0.5 m, with the axis's legs parting lower (0.45 m, as where thighs touch)
    and ``extra`` pieces added as they are (not joined)."""
    def box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
        return trimesh.creation.box(bounds=[lo, hi])

    parts = [box((-0.2, 0.5, -0.1), (0.2, 1.0, 0.1)), box((-0.18, 0.0, -0.07), (-0.04, 0.5, 0.07)),
             box((0.04, 0.0, -0.07), (0.18, 0.5, 0.07)), *extra]
    tm = trimesh.util.concatenate(parts)
    mesh = samples.to_mesh(samples.Sample(tm, {}, {}, "humanoid"))
    legs = [biped_template.LimbPath(np.array([[0.0, 0.45, 0.0], [x, 0.44, 0.0], [x, 0.0, 0.0]]),
                                    np.full(3, 0.07), [], [], [0, 1]) for x in (-0.11, 0.11)]
    return biped_template._crotch_height(mesh, legs, 0.45, 0.6, np.array([0.0, 1.0, 0.0]))


def test_the_crotch_is_the_torsos_underside_above_a_strap_between_the_legs() -> None:
    """A strap hanging between the legs below where the axis's legs part, and an open sheet
    above (the line's crossings no longer nest), leave the crotch at the torso's underside,
    not at the strap; a thin plate inside the torso, around the height probed, is no
    underside."""
    strap = trimesh.creation.box(bounds=[(-0.03, 0.40, -0.02), (0.03, 0.44, 0.02)])
    sheet = trimesh.Trimesh([[-0.3, 1.1, -0.3], [0.3, 1.1, -0.3], [0.0, 1.1, 0.3]], [[0, 1, 2]])
    assert _crotch_of() == pytest.approx(0.5)
    assert _crotch_of(strap, sheet) == pytest.approx(0.5)
    plate = trimesh.creation.box(bounds=[(-0.1, 0.58, -0.05), (0.1, 0.61, 0.05)])
    found = _crotch_of(strap, sheet, plate)
    assert found is not None and found < 0.55


def test_a_part_overlapping_the_torso_is_no_underside() -> None:
    """A robot's chest modelled as a shell of its own that starts inside its waist: the
    vertical line enters the chest's bottom from inside the waist, so that surface is no
    underside, however thick the chest; the crotch stays at the waist's underside."""
    chest = trimesh.creation.box(bounds=[(-0.15, 0.58, -0.08), (0.15, 0.9, 0.08)])
    assert _crotch_of(chest) == pytest.approx(0.5)
    strap = trimesh.creation.box(bounds=[(-0.03, 0.40, -0.02), (0.03, 0.44, 0.02)])
    assert _crotch_of(strap, chest) == pytest.approx(0.5)


def test_the_crotch_is_the_first_underside_above_where_the_legs_part() -> None:
    """Where the axis's legs part below the torso's underside (0.45 against 0.5 m), and a
    shirt's shell inside the trousers and an open sheet above keep the crossings from
    nesting, the crotch is the first surface the vertical between the legs enters from
    outside above where the legs part: the trousers' underside, not the shirt's hem."""
    shirt = trimesh.creation.box(bounds=[(-0.15, 0.55, -0.08), (0.15, 1.05, 0.08)])
    sheet = trimesh.Trimesh([[-0.3, 1.1, -0.3], [0.3, 1.1, -0.3], [0.0, 1.1, 0.3]], [[0, 1, 2]])
    assert _crotch_of(shirt, sheet) == pytest.approx(0.5)


@pytest.mark.parametrize("points", [15, 22, 37, 51])
def test_a_bent_limb_bends_at_its_apex_whatever_its_sampling(points: int) -> None:
    """A knee whose turn tightens toward the shin (70 degrees over the middle 40% of the
    limb, the turn rate growing along it): the sharpest local turn lies low, near the
    shin, and its pick moves with the axis's sampling; the joint is the bend's apex, the
    point farthest from the hip-ankle chord, within half a point spacing at every sampling."""
    from autoragdoll.pipeline.biped_template import LimbPath, middle

    s = np.linspace(0.0, 1.0, 4001)
    phi = np.deg2rad(70.0) * np.clip((s - 0.3) / 0.4, 0.0, 1.0) ** 2
    step = np.stack([np.sin(phi), -np.cos(phi), np.zeros_like(s)], axis=1)
    dense = np.concatenate([[np.zeros(3)],
                            np.cumsum(0.5 * (step[1:] + step[:-1]) * np.diff(s)[:, None], axis=0)])
    chord = (dense[-1] - dense[0]) / np.linalg.norm(dense[-1] - dense[0])
    off = dense - dense[0]
    apex = dense[np.argmax(np.linalg.norm(off - np.outer(off @ chord, chord), axis=1))]
    pts = dense[np.linspace(0, len(s) - 1, points).round().astype(int)]
    path = LimbPath(pts, np.full(points, 0.05), [0], [0, 1], [0, points - 1])
    joint = middle(path, 0.0, float(path.arc[-1]), 0.5)
    assert np.linalg.norm(joint - apex) <= 0.5 * float(path.arc[-1]) / (points - 1)


def test_one_stray_axis_point_is_no_bend() -> None:
    """A straight limb whose axis has one point knocked sideways gets its middle joint at
    the share of the straight limb: not at the stray point, nor moved by the length the
    detour adds."""
    from autoragdoll.pipeline.biped_template import LimbPath, middle

    pts = np.stack([np.zeros(21), np.linspace(1.0, 0.0, 21), np.zeros(21)], axis=1)
    pts[13, 0] = 0.15  # 0.65 of the way down, kicked out by 1.5 point spacings
    path = LimbPath(pts, np.full(21, 0.05), [0], [0, 1], [0, 20])
    knee = middle(path, 0.0, float(path.arc[-1]), 0.5)
    assert np.allclose(knee, [0.0, 0.5, 0.0])  # the share of the line, not the stray point
    bent = pts.copy()
    bent[10:, 0] = 0.6 * (bent[10, 1] - bent[10:, 1])  # a real knee bend, 31 degrees
    bent_knee = middle(LimbPath(bent, np.full(21, 0.05), [0], [0, 1], [0, 20]), 0.0,
                       float(np.linalg.norm(np.diff(bent, axis=0), axis=1).sum()), 0.5)
    assert np.allclose(bent_knee, bent[10], atol=1e-9)

def test_a_kink_in_a_straight_limbs_axis_is_no_bend() -> None:
    """A straight arm whose axis zigzags near its root (a sleeve's cuff, a seam between parts)
    turns sharply there but not as a whole: its middle joint goes at the share. A limb that
    does bend keeps its joint at the bend."""
    from autoragdoll.pipeline.biped_template import LimbPath, middle

    pts = np.stack([np.linspace(0.0, 1.0, 21), np.zeros(21), np.zeros(21)], axis=1)
    pts[7:9, 1] = 0.03  # two points at 0.35-0.4 of the arm kicked up (a median keeps them)
    path = LimbPath(pts, np.full(21, 0.05), [0], [0, 1], [0, 20])
    length = float(path.arc[-1])
    assert np.allclose(middle(path, 0.0, length, 0.56), path.at(0.56 * length))
    bent = np.stack([np.linspace(0.0, 1.0, 21), np.zeros(21), np.zeros(21)], axis=1)
    bent[10:, 1] = -0.8 * (bent[10:, 0] - bent[10, 0])  # a real elbow bend, 39 degrees
    elbow = middle(LimbPath(bent, np.full(21, 0.05), [0], [0, 1], [0, 20]), 0.0,
                   float(np.linalg.norm(np.diff(bent, axis=0), axis=1).sum()), 0.56)
    assert np.allclose(elbow, bent[10], atol=1e-9)


def test_the_upper_arm_starts_where_the_axis_leaves_the_torso_whatever_its_spacing() -> None:
    """The arm's root is the exact crossing of the torso's half width on the axis, so a
    coarser or finer axis (another tessellation) moves it by nothing, not by a point's
    spacing."""
    from autoragdoll.pipeline.biped_template import LimbPath, _leaving

    up = np.array([0.0, 1.0, 0.0])
    for n in (7, 12, 31):
        x = np.linspace(0.0, 0.7, n)
        pts = np.stack([x, 1.4 + 0.05 * x, 0.02 * x], axis=1)
        arm = _leaving(LimbPath(pts, np.full(n, 0.05), [0], [0, 1], [0, n - 1]),
                       np.array([0.0, 1.4, 0.0]), 0.16, up)
        assert arm is not None
        root = arm.points[0]
        assert np.hypot(root[0], root[2]) == pytest.approx(0.16, abs=1e-9), n
        assert np.allclose(arm.points[-1], pts[-1])


def _skirted() -> samples.Sample:
    """The T-posed sample in a hollow dress (waist 1.04 m, hem 0.62 m), with each leg a mesh
    piece of its own whose top (0.975 m) hides under the dress, as game models are built."""
    import manifold3d
    import trimesh

    def frustum(y0: float, r0: float, y1: float, r1: float) -> manifold3d.Manifold:
        t = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
        pts = [(r * np.cos(a), y, 0.7 * r * np.sin(a)) for y, r in ((y0, r0), (y1, r1)) for a in t]
        return samples._blob(pts, 0.004, 24)

    base = samples.humanoid()
    j = base.joints
    upper = [samples._blob([(-0.11, 1.12, 0.0), (0.11, 1.12, 0.0), (-0.14, 1.38, 0.0),
                            (0.14, 1.38, 0.0)], 0.11, 24),
             samples._capsule(j["chest"], j["neck"], 0.055, 24),
             manifold3d.Manifold.sphere(0.11, 24).translate((0.0, 1.64, 0.0)),
             frustum(1.04, 0.16, 0.62, 0.30) - frustum(1.0, 0.14, 0.55, 0.30)]
    pieces = []
    for s in ("_l", "_r"):
        upper += [samples._capsule(j["shoulder" + s], j["elbow" + s], 0.05, 24),
                  samples._capsule(j["elbow" + s], j["wrist" + s], 0.042, 24),
                  samples._capsule(j["wrist" + s], j["hand" + s], 0.035, 24)]
        pieces.append(samples._to_trimesh([
            samples._capsule(j["hip" + s], j["knee" + s], 0.075, 24),
            samples._capsule(j["knee" + s], j["ankle" + s], 0.058, 24),
            samples._capsule(j["ankle" + s], j["toe" + s], 0.045, 24)], 24))
    mesh = trimesh.util.concatenate([samples._to_trimesh(upper, 24), *pieces])
    return samples.Sample(mesh, j, base.parents, "humanoid")


def test_legs_modelled_apart_under_a_skirt_get_their_hips_at_the_legs_tops() -> None:
    """The axis's legs part at the hem (0.62 m), far below the hips; each leg being a piece
    of its own, its hip joint goes just under the piece's top, at the true hip (0.90 m),
    and the knee follows. The hem's corners, which the axis runs out to with the dress
    above, are no limbs: every joint is a humanBone. Every joint stays inside the mesh."""
    from autoragdoll.pipeline.orchestrator import MeshSource

    s = _skirted()
    res = run_pipeline(MeshSource(s.mesh.export(file_type="glb"), "glb"),
                       PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "biped"
    for side, sfx in (("left", "_l"), ("right", "_r")):
        for bone, joint, tol in (("UpperLeg", "hip", 0.06), ("LowerLeg", "knee", 0.08)):
            got = skel.positions[skel.names.index(skel.humanoid[side + bone])]
            err = float(np.linalg.norm(got - np.array(s.joints[joint + sfx])))
            assert err < tol, (side + bone, err)
    assert skel.diagnostics["joints_inside"] == 1.0
    assert set(skel.names) == set(skel.humanoid.values()), skel.names


def test_forward_and_the_characters_own_left() -> None:
    """The sample faces +Z (toes ahead) with its *_l limbs at +x: left is up x forward."""
    res = _run("humanoid")
    skel = res.skeleton
    assert skel.forward is not None
    assert skel.forward @ np.array([0.0, 0.0, 1.0]) > 0.95
    assert skel.diagnostics["forward"]["confidence"] > 0.5
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for bone in ("Hand", "Foot", "UpperArm", "UpperLeg"):
            assert sign * _joint(res, side + bone)[0] > 0.03, side + bone
    doc = json.loads(res.artifacts["skeleton.json"])
    assert doc["classification"] == "biped"
    assert np.allclose(doc["forward"], skel.forward, atol=1e-5)
    assert doc["humanoid"] == skel.humanoid


@pytest.mark.parametrize("seed", [0, 1])
def test_biped_is_stable_under_rotation_and_scale(seed: int) -> None:
    base = _run("humanoid")
    rot = Rotation.random(random_state=seed).as_matrix()
    moved = run_pipeline(_moved(base.mesh, rot, 2.5), PipelineOptions())
    skel = moved.skeleton
    assert skel.classification == "biped"
    assert skel.forward is not None and skel.forward @ (rot @ base.skeleton.forward) > 0.95
    for bone in ("leftHand", "rightFoot", "leftLowerLeg", "head"):
        want = rot @ _joint(base, bone) * 2.5 + np.array([0.3, -2.0, 5.0])
        assert np.linalg.norm(_joint(moved, bone) - want) < 0.05 * 2.5 * 1.75, bone


def test_mirrored_figure_keeps_its_own_left() -> None:
    """Seen from behind (the tied second view of a symmetric figure) or turned around, the
    figure's left hand is still the one on its left."""
    base = _run("humanoid")
    rot = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    turned = run_pipeline(_moved(base.mesh, rot, 1.0), PipelineOptions())
    assert turned.skeleton.forward is not None
    assert turned.skeleton.forward @ np.array([0.0, 0.0, -1.0]) > 0.95
    assert _joint(turned, "leftHand")[0] < -0.3  # the figure's left is now at -x


@pytest.mark.parametrize(("scheme", "hips", "thigh"), [
    ("standard", "pelvis", "thigh_l"), ("vrm", "hips", "leftUpperLeg"),
    ("mixamo", "mixamorig:Hips", "mixamorig:LeftUpLeg"), ("unreal", "pelvis", "thigh_l"),
])
def test_bone_names_reach_every_artifact(scheme: str, hips: str, thigh: str) -> None:
    res = _run("humanoid", scheme)
    skel = res.skeleton
    assert skel.names[skel.root] == hips
    assert skel.humanoid["leftUpperLeg"] == thigh and skel.humanoid["hips"] == hips
    if scheme == "unreal":
        assert skel.humanoid["spine"] == "spine_01" and skel.humanoid["leftLowerLeg"] == "calf_l"
    doc = json.loads(res.artifacts["skeleton.json"])
    assert {j["name"] for j in doc["joints"]} == set(skel.names)
    glb = pygltflib.GLTF2.load_from_bytes(res.artifacts["rigged.glb"])
    nodes = {n.name for n in glb.nodes}
    assert {hips, thigh} <= nodes
    bones = {b["bone"] for b in json.loads(res.artifacts["ragdoll.json"])["bodies"]}
    assert bones <= set(skel.names) and hips in bones
    xml = ET.parse(io.BytesIO(res.artifacts["ragdoll.xml"])).getroot()
    names = {e.get("name") for e in xml.iter("body")}
    assert any(n and thigh in n for n in names)


def test_quadruped_template_roles_facing_and_sides() -> None:
    """The sample's head is at +X: front legs nearer +X, its left (up x forward) at -Z."""
    res = _run("quadruped")
    skel = res.skeleton
    q = skel.quadruped
    legs = ("front_left", "front_right", "hind_left", "hind_right")
    assert {"pelvis", "spine", "chest", "neck", "head", "tail"} <= set(q)
    assert ({f"{leg}_{part}" for leg in legs for part in ("upper", "lower", "hock", "foot", "toe")}
            <= set(q))
    assert skel.forward is not None and skel.forward @ np.array([1.0, 0.0, 0.0]) > 0.95
    pos = {role: skel.positions[skel.names.index(name)] for role, name in q.items()}
    for side in ("left", "right"):
        assert pos[f"front_{side}_foot"][0] > pos[f"hind_{side}_foot"][0] + 0.3
    for where in ("front", "hind"):
        for k in ("lower", "hock", "foot"):  # each leg's joints on its own side
            assert pos[f"{where}_left_{k}"][2] < -0.1 and pos[f"{where}_right_{k}"][2] > 0.1
        heights = [pos[f"{where}_left_{k}"][1] for k in ("upper", "lower", "hock", "foot")]
        assert heights == sorted(heights, reverse=True) and len(set(heights)) == 4
        for side in ("left", "right"):  # the toe: where the leg meets the ground, under its foot
            toe, foot = pos[f"{where}_{side}_toe"], pos[f"{where}_{side}_foot"]
            assert toe[1] < min(foot[1] - 0.03, 0.1) and np.linalg.norm((toe - foot)[[0, 2]]) < 0.05
    assert pos["head"][0] > pos["chest"][0] > pos["pelvis"][0] > pos["tail"][0]
    along = [pos[k][0] for k in ("pelvis", "spine_1", "spine", "spine_3", "chest")]
    gaps = np.diff(along)  # the spine's joints evenly spaced from the pelvis to the chest
    assert gaps.min() > 0 and gaps.max() < 1.5 * gaps.min()
    neck = [pos[k] for k in ("chest", "neck", "neck_2", "head")]
    assert all(float((b - a) @ (pos["head"] - pos["chest"])) > 0
               for a, b in itertools.pairwise(neck))
    doc = json.loads(res.artifacts["skeleton.json"])
    assert doc["quadruped"] == q and doc["classification"] == "quadruped"
    assert "humanoid" not in doc


def test_a_quadrupeds_spine_runs_through_the_middle_of_its_body() -> None:
    """The sample's body is a capsule of radius 0.2 m around y = 0.95 m. The axis's ends
    there are where the legs meet it, low in the body (about 0.88 m); the pelvis, spine and
    chest joints sit at the body's middle all the same, inside it."""
    skel = _run("quadruped").skeleton
    q = skel.quadruped
    for role in ("pelvis", "spine", "chest"):
        y = skel.positions[skel.names.index(q[role])][1]
        assert abs(y - 0.95) < 0.04, (role, y)
    assert skel.diagnostics["joints_inside"] == 1.0


def test_quadruped_legs_seen_one_behind_the_other_get_their_own_roots() -> None:
    """The side view hides each far leg behind its twin: every leg's upper joint still sits
    on that leg's own line (the sample's hips and shoulders: 0.45 m ahead of or behind the
    middle, 0.17 m either side, 0.85 m up)."""
    skel = _run("quadruped").skeleton
    pos = {role: skel.positions[skel.names.index(name)] for role, name in skel.quadruped.items()}
    for where in ("front", "hind"):
        lat = []
        for side in ("left", "right"):
            upper, foot = pos[f"{where}_{side}_upper"], pos[f"{where}_{side}_foot"]
            assert abs(upper[2] - np.sign(foot[2]) * 0.17) < 0.05
            assert abs(upper[1] - 0.85) < 0.1
            assert abs(upper[0] - (0.45 if where == "front" else -0.45)) < 0.05
            lat.append(upper[2])
        assert abs(lat[0] - lat[1]) > 0.25


def _with_side_growth(tip_x: float) -> PipelineResult:
    """The T-posed sample with a capsule (radius 4.5 cm) out of its torso's side at 1.15 m,
    ending at ``tip_x`` (the torso's side is at about 0.23 m)."""
    import manifold3d

    base = samples.humanoid()
    body = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32)))
    growth = samples._capsule((0.15, 1.15, 0.0), (tip_x, 1.15, 0.0), 0.045, 24)
    s = samples.Sample(samples._to_trimesh([body, growth], 24), base.joints, base.parents,
                       "humanoid")
    return run_pipeline(samples.to_mesh(s), PipelineOptions())


@pytest.mark.parametrize(("tip_x", "extra"), [(0.33, False), (0.7, True)])
def test_a_short_growth_on_the_torso_is_no_limb_a_long_one_is(tip_x: float, extra: bool) -> None:
    """A bump reaching less than half the torso's half width past its side adds no joints;
    one reaching two half widths past it keeps a chain of its own."""
    skel = _with_side_growth(tip_x).skeleton
    assert skel.classification == "biped"
    assert not any(n.endswith("_end") for n in skel.names)  # chain tips are not written
    others = [skel.positions[i] for i, n in enumerate(skel.names)
              if n not in set(skel.humanoid.values())]
    assert bool(others) == extra
    if extra:  # the growth's last joint lies well past the torso's side (0.23 m)
        assert max(p[0] for p in others) > 0.4


def _with_fingers() -> PipelineResult:
    """The T-posed sample with three fingers (capsules, radius 1.4 cm) fanned out of each
    hand's end (x = 0.80 m): the middle one 15 cm long, its neighbours 11 and 12 cm."""
    import manifold3d

    base = samples.humanoid()
    parts = [manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32)))]
    for sx in (1.0, -1.0):
        for dy, length in ((-0.05, 0.11), (0.0, 0.15), (0.05, 0.12)):
            parts.append(samples._capsule((sx * 0.80, 1.42, 0.0),
                                          (sx * (0.80 + length), 1.42 + dy, 0.0), 0.014, 24))
    s = samples.Sample(samples._to_trimesh(parts, 24), base.joints, base.parents, "humanoid")
    return run_pipeline(samples.to_mesh(s), PipelineOptions())


def test_separated_fingers_get_phalanx_chains_a_closed_hand_none() -> None:
    """Fingers apart in the mesh: the longest gets the middle finger's proximal (where it
    leaves the hand), intermediate and distal joints in order out to its tip (0.95 m), and
    each other finger a chain of intermediate and distal joints (its tip is not written). The plain sample's
    hands (one capsule each) get no finger joints."""
    res = _with_fingers()
    skel = res.skeleton
    assert skel.classification == "biped"
    index = {n: i for i, n in enumerate(skel.names)}
    for side, sx in (("left", 1.0), ("right", -1.0)):
        xs = [sx * _joint(res, f"{side}Middle{p}")[0]
              for p in ("Proximal", "Intermediate", "Distal")]
        assert 0.80 <= xs[0] < xs[1] < xs[2] < 0.95
        assert all(abs(_joint(res, f"{side}Middle{p}")[1] - 1.42) < 0.02
                   for p in ("Proximal", "Intermediate", "Distal"))
        hand = {index[skel.humanoid[f"{side}{b}"]] for b in ("Hand", "MiddleProximal")}
        others = [i for i in range(len(skel.names)) if int(skel.parents[i]) in hand
                  and skel.names[i] not in skel.humanoid.values()]
        assert others, "no other finger found"
        for i in others:
            chain = [i]
            while (kids := np.flatnonzero(skel.parents == chain[-1])).size:
                chain.append(int(kids[0]))
            assert len(chain) == 2  # intermediate, distal
            assert all(sx * skel.positions[j][0] > 0.80 for j in chain)
    assert skel.diagnostics["joints_inside"] == 1.0
    plain = _run("humanoid").skeleton.humanoid
    assert not any("Middle" in bone for bone in plain)


def test_quadruped_tail_joint_sits_at_the_tails_root() -> None:
    """The tail's first joint is where the tail leaves the body (the sample's body ends
    0.2 m behind its hips, at x = -0.65), not at the pelvis; tail_mid lies between it and
    the tip."""
    skel = _run("quadruped", end_joints=True).skeleton
    pos = {role: skel.positions[skel.names.index(name)] for role, name in skel.quadruped.items()}
    tip = skel.positions[skel.names.index("tail_end")]
    assert abs(pos["tail"][0] + 0.65) < 0.1
    assert pos["tail"][0] < pos["pelvis"][0] - 0.08
    assert tip[0] < pos["tail_mid"][0] < pos["tail"][0]


@pytest.mark.parametrize(("scheme", "back"), [
    ("mixamo", ["mixamorig:Pelvis", "mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Spine2",
                "mixamorig:Spine3"]),
    ("unreal", ["pelvis", "spine_01", "spine_02", "spine_03", "spine_04"]),
])
def test_a_quadrupeds_back_is_numbered_from_the_pelvis(scheme: str, back: list[str]) -> None:
    """Under Mixamo's and Unreal's names the quadruped's back runs pelvis, then the spine's
    joints numbered in order to the chest, each the parent of the next; names are unique."""
    skel = _run("quadruped", bone_names=scheme).skeleton
    q = skel.quadruped
    assert [q[r] for r in ("pelvis", "spine_1", "spine", "spine_3", "chest")] == back
    idx = [skel.names.index(n) for n in back]
    assert [int(skel.parents[i]) for i in idx[1:]] == idx[:-1]
    assert len(set(skel.names)) == len(skel.names)


def _long_tailed() -> samples.Sample:
    """The sample quadruped with a tail 0.75 m long (0.55 of its height) sweeping down."""
    import manifold3d

    base = samples.quadruped()
    j = dict(base.joints, tail=(-1.15, 0.7, 0.0), tail_tip=(-1.35, 0.35, 0.0))
    m = base.mesh
    body = manifold3d.Manifold(manifold3d.Mesh(np.asarray(m.vertices, np.float32),
                                               np.asarray(m.faces, np.uint32)))
    parts = [body, samples._capsule(j["pelvis"], j["tail"], 0.045, 24),
             samples._capsule(j["tail"], j["tail_tip"], 0.035, 24)]
    return samples.Sample(samples._to_trimesh(parts, 24), j, base.parents, "quadruped")


def test_a_long_tail_gets_joints_along_it_to_near_its_tip() -> None:
    """A long tail gets joints at a quarter, half and three quarters of its length, in
    order from its root towards the tip, evenly spaced, the last low on the tail's line."""
    res = run_pipeline(samples.to_mesh(_long_tailed()), PipelineOptions(end_joints=True))
    skel = res.skeleton
    pos = {role: skel.positions[skel.names.index(name)] for role, name in skel.quadruped.items()}
    tip = skel.positions[skel.names.index("tail_end")]
    chain = [pos[k] for k in ("tail", "tail_1", "tail_mid", "tail_3")] + [tip]
    gaps = [float(np.linalg.norm(b - a)) for a, b in itertools.pairwise(chain)]
    assert all(g > 0.08 for g in gaps) and max(gaps[1:3]) < 1.6 * min(gaps[1:3])
    assert [p[0] for p in chain] == sorted((p[0] for p in chain), reverse=True)
    assert pos["tail_3"][1] < pos["tail_1"][1] and abs(pos["tail_3"][2]) < 0.03


@pytest.mark.parametrize(("root", "tip"), [((0.07, 1.6), (0.2, 2.6)), ((0.07, 1.66), (0.15, 2.7))])
def test_ears_longer_than_the_arms_are_not_arms(root: tuple[float, float],
                                                tip: tuple[float, float]) -> None:
    """Two ears a metre tall on the T-posed sample's head reach further from the neck than
    its arms: the arms are still the level limbs, each hand out at its side, below the head
    (one ear was taken for an arm)."""
    import manifold3d

    base = samples.humanoid()
    m = base.mesh
    body = manifold3d.Manifold(manifold3d.Mesh(np.asarray(m.vertices, np.float32),
                                               np.asarray(m.faces, np.uint32)))
    ears = [samples._capsule((s * root[0], root[1], 0.0), (s * tip[0], tip[1], 0.0), 0.04, 24)
            for s in (-1.0, 1.0)]
    mesh = samples._to_trimesh([body, *ears], 24)
    res = run_pipeline(samples.to_mesh(samples.Sample(mesh, base.joints, base.parents, "humanoid")),
                       PipelineOptions())
    hands = [_joint(res, f"{side}Hand") for side in ("left", "right")]
    assert all(h[1] < 1.5 and abs(h[0]) > 0.5 for h in hands) and hands[0][0] * hands[1][0] < 0


def test_a_biped_with_splayed_feet_is_still_a_biped() -> None:
    """Feet turned out flat along the ground put the toe tips 1.2 m apart (0.66 of the
    height, wider than a biped's stance); the legs stand 0.24 m apart above the feet, so the
    figure is a biped with its feet on the right sides."""
    import manifold3d

    base = samples.humanoid()
    parts = [manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32)))]
    for sx in (1.0, -1.0):
        parts.append(samples._capsule((sx * 0.12, 0.09, 0.0), (sx * 0.58, 0.05, 0.04), 0.045, 24))
    s = samples.Sample(samples._to_trimesh(parts, 24), base.joints, base.parents, "humanoid")
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "biped", skel.diagnostics["classification"]
    left = np.cross(skel.up, skel.forward)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        foot = skel.positions[skel.names.index(skel.humanoid[f"{side}Foot"])]
        assert sign * float(foot @ left) > 0.1


def _lowered_arm(angle_deg: float) -> dict[str, tuple[float, float, float]]:
    """The sample's left arm (shoulder at 1.42 m) turned ``angle_deg`` down from T-pose."""
    a = np.deg2rad(angle_deg)
    d = np.array([np.cos(a), -np.sin(a), 0.0])
    shoulder = np.array([0.19, 1.42, 0.0])
    pts = {"shoulder_l": shoulder, "elbow_l": shoulder + 0.27 * d,
           "wrist_l": shoulder + 0.53 * d, "hand_l": shoulder + 0.63 * d}
    return {k: (float(v[0]), float(v[1]), float(v[2])) for k, v in pts.items()}


@pytest.mark.parametrize("angle", [45.0, 70.0, 80.0])
def test_arms_held_down_get_their_shoulders_elbows_and_wrists(angle: float) -> None:
    """A-pose to arms almost at the sides: an arm's axis meets the torso at the armpit, well
    below the shoulder; the figure is still a biped and its arm joints sit within 4% of the
    height (7 cm) of the true shoulder, elbow and wrist."""
    s = samples.humanoid(arms=_lowered_arm(angle))
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "biped", skel.diagnostics["classification"]
    for side, sfx in (("left", "_l"), ("right", "_r")):
        for bone, joint in (("UpperArm", "shoulder"), ("LowerArm", "elbow"), ("Hand", "wrist")):
            got = skel.positions[skel.names.index(skel.humanoid[side + bone])]
            err = float(np.linalg.norm(got - np.array(s.joints[joint + sfx])))
            assert err < 0.07, (side + bone, err)


def test_a_quadrupeds_head_runs_to_its_muzzle_not_to_its_ears() -> None:
    """Ears 25 cm tall on the sample's head stand higher than its muzzle (out to x = 1.21 m);
    the head chain still runs out to the muzzle, and the head joint lies between neck and
    muzzle."""
    import manifold3d

    base = samples.quadruped()
    parts = [manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32)))]
    for z in (0.05, -0.05):
        parts.append(samples._capsule((0.84, 1.40, z), (0.80, 1.65, z), 0.03, 24))
    parts.append(samples._capsule((0.95, 1.35, 0.0), (1.15, 1.28, 0.0), 0.06, 24))
    s = samples.Sample(samples._to_trimesh(parts, 24), base.joints, base.parents, "quadruped")
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False,
                                                            end_joints=True)).skeleton
    assert skel.classification == "quadruped", skel.diagnostics["classification"]
    tip = skel.positions[skel.names.index("head_end")]
    head = skel.positions[skel.names.index(skel.quadruped["head"])]
    assert tip[0] > 1.1 and tip[1] < 1.45
    assert 0.75 < head[0] < tip[0]


def test_boxy_shoes_with_a_leaf_at_each_corner_are_two_feet() -> None:
    """Shoes 20 cm wide seen from the front end in two leaves each (the outline's corners,
    meeting at one junction inside the shoe): four leaves on the ground, yet two feet, and
    the figure is a biped with its feet in its shoes."""
    import manifold3d

    base = samples.humanoid()
    parts = [manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32)))]
    for ankle in ("ankle_l", "ankle_r"):
        x, _, z = base.joints[ankle]
        parts.append(manifold3d.Manifold.cube([0.2, 0.1, 0.3], True).translate([x, 0.05, z + 0.05]))
    s = samples.Sample(samples._to_trimesh(parts, 24), base.joints, base.parents, "humanoid")
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "biped", skel.diagnostics["classification"]
    for side, sfx in (("left", "_l"), ("right", "_r")):
        foot = skel.positions[skel.names.index(skel.humanoid[f"{side}Foot"])]
        assert abs(float(foot[0]) - s.joints["ankle" + sfx][0]) < 0.08, (side, foot)


def test_a_hats_wide_brim_still_crowns_a_biped() -> None:
    """A flat brim 50 cm wide on the head: the head's leaves are the brim's corners, whose
    short chains point sideways from a junction inside the head, none of them up; the
    highest still marks the head, and the figure is a biped with its head under the hat."""
    import manifold3d

    base = samples.humanoid()
    parts = [manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32))),
        manifold3d.Manifold.cube([0.5, 0.05, 0.5], True).translate([0.0, 1.66, 0.0])]
    s = samples.Sample(samples._to_trimesh(parts, 24), base.joints, base.parents, "humanoid")
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "biped", skel.diagnostics["classification"]
    head = skel.positions[skel.names.index(skel.humanoid["head"])]
    assert abs(float(head[0])) < 0.05 and 1.45 < float(head[1]) < 1.75, head


def test_a_stocky_figures_touching_legs_still_part_at_a_crotch() -> None:
    """Legs 24 cm thick whose capsules overlap by 3 cm: the outline is only notched between
    the feet (under 5% of the height, too low for a crotch), yet the two legs' chains meet
    at one junction above the notch: the figure is a biped, one foot on each side."""
    parts = _block_figure(leg=(0.105, 0.12, 0.5, 0.12), torso=(0.5, 0.55, 0.3, 0.75),
                          head=(0.45, 1.25), arm=(0.9, 0.07, 0.25, 0.65))
    s = samples.Sample(samples._to_trimesh(parts, 24), {}, {}, "stocky")
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "biped", skel.diagnostics["classification"]
    feet = [skel.positions[skel.names.index(skel.humanoid[f"{side}Foot"])][0]
            for side in ("left", "right")]
    assert min(abs(f) for f in feet) > 0.05 and feet[0] * feet[1] < 0, feet


def _block_figure(leg: tuple[float, float, float, float],
                  torso: tuple[float, float, float, float], head: tuple[float, float],
                  arm: tuple[float, float, float, float]) -> list[Any]:
    """Manifold parts of a figure of blocks: capsule legs (x of each, bottom and top centre
    heights, radius), a box torso (width, height, depth, centre height), a cube head (side,
    centre height) and capsule arms (height, radius, inner and outer x)."""
    import manifold3d

    x, bottom, top, r = leg
    ay, ar, x0, x1 = arm
    parts = [samples._capsule((sx * x, bottom, 0.0), (sx * x, top, 0.0), r, 24)
             for sx in (1.0, -1.0)]
    parts += [manifold3d.Manifold.cube(list(torso[:3]), True).translate([0.0, torso[3], 0.0]),
              manifold3d.Manifold.cube([head[0]] * 3, True).translate([0.0, head[1], 0.0])]
    parts += [samples._capsule((sx * x0, ay, 0.0), (sx * x1, ay, 0.0), ar, 24)
              for sx in (1.0, -1.0)]
    return parts


def _blocky(bun: bool, feet: float) -> trimesh.Trimesh:
    """A blocky figure front-back symmetric but for a bun at the back of its head (``bun``)
    and box feet ``feet`` m long reaching forward (+z) from the ankles (0: none)."""
    import manifold3d

    parts = _block_figure(leg=(0.11, 0.1, 0.75, 0.09), torso=(0.45, 0.6, 0.28, 1.0),
                          head=(0.34, 1.5), arm=(1.2, 0.06, 0.22, 0.75))
    if bun:
        parts.append(manifold3d.Manifold.cube([0.2, 0.2, 0.2], True).translate([0.0, 1.5, -0.22]))
    if feet:
        parts += [manifold3d.Manifold.cube([0.12, 0.08, feet], True)
                  .translate([sx * 0.11, 0.04, feet / 2 - 0.05]) for sx in (1.0, -1.0)]
    return samples._to_trimesh(parts, 24)


def _facing(mesh: trimesh.Trimesh, fmt: str) -> float:
    """The z of the forward found for ``mesh`` written as ``fmt``."""
    data = (trimesh.Scene([mesh]).export(file_type="glb") if fmt == "glb"
            else mesh.export(file_type="obj").encode())
    skel = run_pipeline(MeshSource(data, fmt), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "biped" and skel.forward is not None
    return float(skel.forward[2])


def test_a_gltf_figure_its_shape_cannot_orient_faces_gltfs_front() -> None:
    """Straight legs, no feet, and a bun that makes the head reach further back than its
    face: from the shape alone the figure faces -z, as an OBJ it does; glTF's stated front
    (+z) outweighs so weak a cue, and the same figure as a GLB faces +z."""
    figure = _blocky(bun=True, feet=0.0)
    assert _facing(figure, "obj") < -0.9
    assert _facing(figure, "glb") > 0.9


def test_feet_outweigh_gltfs_front_in_a_turned_figure() -> None:
    """Feet 36 cm long say which way a figure faces more clearly than the format's
    convention: turned to face -z, the GLB faces -z."""
    figure = _blocky(bun=False, feet=0.36)
    figure.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [0.0, 1.0, 0.0]))
    assert _facing(figure, "glb") < -0.9


def test_a_leg_pair_off_the_body_line_is_named_by_its_own_order() -> None:
    """A forward estimate a little off the body's puts both front feet on one side of the
    body line: the leg standing further along the animal's left is still the left one, and
    the other the right (never two lefts, never swapped)."""
    left = np.array([0.0, 0.0, -1.0])
    centre = np.zeros(3)

    def leg(z: float) -> dict[str, np.ndarray]:
        return {k: np.array([1.0, h, z]) for k, h in (("upper", 1.0), ("lower", 0.5),
                                                      ("foot", 0.1), ("toe", 0.0))}

    for a, b in ((0.3, 0.6), (-0.6, -0.3), (-0.2, 0.2)):  # both right, both left, astride
        names = quadruped_template._sides("front", [leg(a), leg(b)], centre, left)
        assert names == ["front_left", "front_right"]  # a is further along left (-z)
        assert quadruped_template._sides("front", [leg(b), leg(a)], centre, left) == names[::-1]
    assert quadruped_template._sides("hind", [leg(-0.4)], centre, left) == ["hind_left"]


def _long_necked_humanoid() -> Mesh:
    """The sample humanoid with its head raised on a neck 0.45 m long (shoulders' top at
    1.47 m, the head's centre at 1.86 m)."""
    base = samples.make("humanoid")
    n, j = 24, base.joints
    parts = [
        samples._blob([(-0.11, 0.98, 0.0), (0.11, 0.98, 0.0), (-0.14, 1.38, 0.0),
                       (0.14, 1.38, 0.0)], 0.11, n),
        samples._capsule(j["chest"], (0.0, 1.75, 0.0), 0.05, n),
        samples.manifold3d.Manifold.sphere(0.11, n).translate((0.0, 1.86, 0.0)),
    ]
    for s in ("_l", "_r"):
        for a, b, r in (("shoulder", "elbow", 0.05), ("elbow", "wrist", 0.042),
                        ("wrist", "hand", 0.035), ("hip", "knee", 0.075),
                        ("knee", "ankle", 0.058), ("ankle", "toe", 0.045)):
            parts.append(samples._capsule(j[a + s], j[b + s], r, n))
    sample = samples.Sample(samples._to_trimesh(parts, n), j, base.parents, "humanoid")
    return samples.to_mesh(sample)


def test_a_long_neck_gets_its_neck_joint_at_the_shoulders_and_its_head_above() -> None:
    """The neck joint is the neck's base, at the top of the shoulders, not where the spine's
    axis meets the head far above; the head joint stands on the neck, and the torso's joints
    keep their shares of the way up to the neck."""
    res = run_pipeline(_long_necked_humanoid(), PipelineOptions())
    skel = res.skeleton
    assert skel.classification == "biped"
    neck, head = _joint(res, "neck"), _joint(res, "head")
    assert abs(float(neck[1]) - 1.47) < 0.05, neck
    assert 1.6 < float(head[1]) < 1.86, head
    shares = torso_shares(skel)
    for bone, want in (("hips", 0.1), ("spine", 0.3), ("chest", 0.5)):
        assert abs(shares[bone] - want) < 0.05, shares


def _robot_curve(arm_rise: float) -> tuple[Any, dict[str, int]]:
    """A biped's curve skeleton whose axis put the neck (1.2 m) below the shoulders: both
    arms leave the head's path at a fork at 1.45 m, rising by ``arm_rise`` to their tips."""
    from autoragdoll.pipeline.results import CurveSkeleton

    nodes = np.array([[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.9, 0.0], [0.0, 1.2, 0.0],
                      [0.0, 1.45, 0.0], [0.0, 1.8, 0.0], [-0.8, 1.45 + arm_rise, 0.0],
                      [0.8, 1.45 + arm_rise, 0.0], [0.0, 1.05, 0.0]])
    pairs = [(0, 2), (1, 2), (2, 8), (8, 3), (3, 4), (4, 5), (4, 6), (4, 7)]
    branches = tuple(np.linspace(nodes[a], nodes[z], 9) for a, z in pairs)
    curve = CurveSkeleton(nodes=nodes, branches=branches, branch_nodes=np.array(pairs),
                          branch_radius=tuple(np.full(9, 0.05) for _ in pairs),
                          method="raycast")
    roles = {"foot_l": 0, "foot_r": 1, "pelvis": 2, "chest": 8, "neck": 3, "head": 5}
    return curve, roles


def test_arms_above_a_low_neck_move_the_neck_up_to_their_fork() -> None:
    """Arms that leave the head's path above the axis's neck (a robot's boxy chest seen as
    its neck) are found once the neck moves up to their fork; the spine then runs to the
    fork and the head from it. Two branches there that stand up (ears, a crest) are no
    arms."""
    up = np.array([0.0, 1.0, 0.0])
    curve, roles = _robot_curve(0.0)
    g = biped_template.curve_graph(curve)
    spine = biped_template.limb_path(g, curve, roles["pelvis"], roles["neck"])
    head = biped_template.limb_path(g, curve, roles["neck"], roles["head"])
    legs = [biped_template.limb_path(g, curve, roles["pelvis"], roles[f])
            for f in ("foot_l", "foot_r")]
    assert biped_template._arms(g, curve, roles, spine, head, legs, up, 1.8) is None
    spine2, head2, arms = biped_template._neck_above_arms(g, curve, roles, spine, head, legs,
                                                          up, 1.8)
    assert arms is not None
    assert spine2.nodes == [2, 8, 3, 4] and head2.nodes == [4, 5]
    assert sorted(a.nodes[-1] for a in arms) == [6, 7]
    curve, roles = _robot_curve(0.6)  # tips 0.6 m above the fork: raised
    g = biped_template.curve_graph(curve)
    spine = biped_template.limb_path(g, curve, roles["pelvis"], roles["neck"])
    head = biped_template.limb_path(g, curve, roles["neck"], roles["head"])
    legs = [biped_template.limb_path(g, curve, roles["pelvis"], roles[f])
            for f in ("foot_l", "foot_r")]
    assert biped_template._neck_above_arms(g, curve, roles, spine, head, legs, up, 1.8)[2] is None


def test_a_held_down_arms_upper_arm_rises_to_shoulder_height_at_its_own_depth() -> None:
    """An arm held down whose axis leaves the torso low and shallow (A-pose, the armpit's
    outline bending the axis): its upper arm goes back up the arm's line, as seen from the
    front, to the shoulder's height, no nearer the spine sideways than SHOULDER_INSET half
    widths (the line gets there lower, and goes on straight up), and at the depth of the arm's
    line; it never swings behind the body or across to the other side."""
    from autoragdoll.pipeline.biped_template import SHOULDER_INSET, SHOULDER_RISE, LimbPath

    up = np.array([0.0, 1.0, 0.0])
    chest, neck, half_width = np.array([0.0, 1.4, 0.0]), np.array([0.0, 1.55, 0.0]), 0.2
    upper = np.linspace([0.225, 1.28, -0.10], [0.35, 1.2, -0.04], 6)
    lower = np.linspace([0.35, 1.2, -0.04], [0.52, 0.91, 0.07], 12)[1:]
    pts = np.vstack([upper, lower])
    limb = LimbPath(pts, np.full(len(pts), 0.04), [0], [0, 1], [0, len(pts) - 1])
    raised = biped_template._raised_root(limb, chest, neck, half_width, up)
    top = raised.points[0]
    assert top[1] == pytest.approx(float(chest[1] + SHOULDER_RISE * (neck[1] - chest[1])))
    side = np.array([pts[-1, 0], 0.0, pts[-1, 2]]) / np.hypot(pts[-1, 0], pts[-1, 2])
    ahead = np.cross(up, side)
    assert SHOULDER_INSET * half_width <= float(top @ side) <= SHOULDER_INSET * half_width + 0.03
    probe = limb.at(biped_template.ARM_PROBE[0] * float(limb.arc[-1]))
    assert float((top - probe) @ ahead) == pytest.approx(0.0, abs=1e-9)


def test_a_body_longer_than_it_is_tall_is_no_biped() -> None:
    """The T-posed humanoid stands: what its arms and head do not drive is narrower than the
    figure is tall. Given a tail 1.5 m long held level behind it, the biped template still
    fits, but that body is now longer than the figure is tall (as a shark's is, whose fins
    the template takes for legs): it is built again without the template, and is no biped."""
    plain = _run("humanoid").skeleton
    assert plain.classification == "biped"
    assert plain.diagnostics["classification"]["biped_standing_ratio"] >= 1.0
    tail = trimesh.creation.capsule(height=1.5, radius=0.06, count=[12, 12])
    tail.apply_translation([0.0, 0.75, -0.8])  # from inside the pelvis straight back
    tm = trimesh.boolean.union([samples.make("humanoid").mesh, tail], engine="manifold")
    skel = run_pipeline(samples.to_mesh(samples.Sample(tm, {}, {}, "humanoid")),
                        PipelineOptions()).skeleton
    ev = skel.diagnostics["classification"]
    # the view kept may be the second look along its thinnest side, where no template fits
    assert ev.get("biped_standing_ratio", 0.0) < 1.0 and not ev["biped_template"]
    assert skel.classification != "biped" and not skel.humanoid


def _spiny_fish() -> trimesh.Trimesh:
    """A thick level body (radius 0.25, 2 m long) with five thin rays (radius 0.025) fanning
    up 1.1 m from its back, a lionfish's dorsal spines."""
    from autoragdoll.pipeline.samples import _capsule, _to_trimesh

    parts = [_capsule((-1.0, 0.5, 0.0), (1.0, 0.5, 0.0), 0.25, 24)]
    parts += [_capsule((x, 0.5, 0.0), (1.4 * x, 1.6, 0.0), 0.025, 12)
              for x in np.linspace(-0.5, 0.5, 5)]
    return _to_trimesh(parts, 24)


def test_thin_rays_on_a_body_are_not_split_like_its_trunk() -> None:
    """Paths from one ray's tip to another's are nearly as long as the body, but a ray a
    tenth as thick as the body is no part of its trunk: it keeps its tip (and any bend)
    and is not cut into even lengths the way a flexible body and tail are."""
    skel = run_pipeline(samples.to_mesh(samples.Sample(_spiny_fish(), {}, {}, "fish")),
                        PipelineOptions()).skeleton
    pos = np.asarray(skel.positions)
    assert skel.classification == "other"
    assert int((pos[:, 1] > 0.85).sum()) <= 5  # at most one joint per ray above the body
    assert int((pos[:, 1] <= 0.85).sum()) >= 4  # the body still bends along its length


def test_a_head_that_never_widens_out_of_its_neck_starts_at_the_neck() -> None:
    """The neck's top is where the spine's axis widens by NECK_WIDEN above its narrowest;
    an axis that stays as wide (a big round head seen whole, no neck between) has no such
    point, and the head then starts at the neck rather than halfway up the head; a narrow
    axis that stops short of the height searched up to ends where the head begins."""
    from autoragdoll.pipeline.biped_template import NECK_WIDEN, LimbPath, _neck_top

    up = np.array([0.0, 1.0, 0.0])
    pts = np.stack([np.zeros(21), np.linspace(1.0, 2.0, 21), np.zeros(21)], axis=1)
    flat = LimbPath(pts, np.full(21, 0.3), [0], [0, 1], [0, 20])
    assert _neck_top(flat, 1.5, up) == -np.inf
    stops = LimbPath(pts[:8], np.full(8, 0.05), [0], [0, 1], [0, 7])  # ends at 1.35 m
    assert _neck_top(stops, 1.5, up) == pytest.approx(1.35)
    radius = np.where(pts[:, 1] < 1.2, 0.1, 0.1 * NECK_WIDEN * 1.5)
    necked = LimbPath(pts, radius, [0], [0, 1], [0, 20])
    assert _neck_top(necked, 1.5, up) == pytest.approx(1.2)


def _antennae(wiggle: float) -> trimesh.Trimesh:
    """A thick level body (radius 0.25) with two thin antennae (radius 0.02) rising 1.2 m
    from its front end, each zigzagging ``wiggle`` to either side of its line."""
    from autoragdoll.pipeline.samples import _capsule, _to_trimesh

    parts = [_capsule((-1.0, 0.5, 0.0), (1.0, 0.5, 0.0), 0.25, 24)]
    for side in (-0.1, 0.1):
        rise = np.linspace(0.0, 1.2, 9)
        pts = [(0.9, 0.6, side)] + [(1.0 + 0.7 * r, 0.6 + r, side + wiggle * (-1) ** i)
                                    for i, r in enumerate(rise)]
        parts += [_capsule(a, b, 0.02, 10) for a, b in zip(pts[:-1], pts[1:], strict=False)]
    return _to_trimesh(parts, 24)


def test_an_antennas_wiggles_of_its_own_width_are_no_bends() -> None:
    """Bends and joint spacing along a branch are measured in its radius, but never in less
    than THIN_FLOOR of the body's: an antenna a twelfth as thick as its body, wiggling by its
    own thickness, is straight at the body's scale and gets no joint at each wiggle (the
    old rule gave the pair 7 joints above the body)."""
    skel = run_pipeline(samples.to_mesh(samples.Sample(_antennae(0.02), {}, {}, "bug")),
                        PipelineOptions()).skeleton
    pos = np.asarray(skel.positions)
    assert int((pos[:, 1] > 0.85).sum()) <= 4  # at most two joints along each antenna
    assert int((pos[:, 1] <= 0.85).sum()) >= 4  # the body still bends along its length


def _foot_points(widen_top: float) -> np.ndarray:
    """Points of a leg 1.0 m tall's lowest quarter: a shin 0.1 m long front to back, and a
    foot 0.25 m long from the ground up to ``widen_top``."""
    rng = np.random.default_rng(3)
    shin = np.column_stack([rng.uniform(-0.05, 0.05, 4000), rng.uniform(0.0, 0.25, 4000)])
    foot = np.column_stack([rng.uniform(-0.05, 0.2, 4000), rng.uniform(0.0, widen_top, 4000)])
    pts = np.vstack([shin, foot])
    return np.column_stack([pts[:, 0], pts[:, 1], np.zeros(len(pts))])


@pytest.mark.parametrize(("widen_top", "ankle"), [(0.05, 0.05), (0.07, 0.07), (0.1, 0.075)])
def test_the_ankle_is_where_the_foot_widens_but_never_a_boots_top(widen_top: float,
                                                                  ankle: float) -> None:
    """The ankle joint is where the foot widens out of the shin, up to ANKLE_RANGE's top
    (0.08 of the height; an adult's ankle is at 0.039): a foot widening out higher up, as
    a boot's or a trouser cuff's top does, puts the ankle no higher than that (it had
    been at the widening's top, here 0.1)."""
    from autoragdoll.pipeline.biped_template import _ankle_height

    up, ahead = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    got = _ankle_height(_foot_points(widen_top), up, ahead, 0.0, 1.0)
    assert got == pytest.approx(ankle, abs=0.011)


def test_a_quadrupeds_legs_stand_on_their_own_sides_of_the_mesh() -> None:
    """Where the lifting leaves two legs of a pair at one depth (both on one side), each
    leg's joints move onto its own side of the mesh's lower legs: the sample's feet stand
    0.17 m either side of its middle."""
    from autoragdoll.pipeline.quadruped_template import LEG_JOINTS, _spread_pairs

    res = _run("quadruped")
    skel, mesh = res.skeleton, res.mesh
    pos = {role: np.array(skel.positions[skel.names.index(name)])
           for role, name in skel.quadruped.items()}
    left = np.cross(np.asarray(skel.up), np.asarray(skel.forward))
    for k in LEG_JOINTS:  # the front right leg laid onto the front left one's side
        p = pos[f"front_right_{k}"]
        pos[f"front_right_{k}"] = p + float((pos[f"front_left_{k}"] - p) @ left) * left
    _spread_pairs(mesh, np.asarray(skel.up), left, pos)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for where in ("front", "hind"):
            assert float(pos[f"{where}_{side}_foot"] @ left) == pytest.approx(sign * 0.17,
                                                                               abs=0.03)


def test_a_quadrupeds_forward_runs_along_its_trunk() -> None:
    """The axis's hind-to-front line turns aside where a leg was lifted to the wrong depth;
    forward runs along the rectangle the four lower legs stand in instead (here the
    sample's +x), unless that is more than TRUNK_TURN_DEG away (then the axis's line stands)."""
    from autoragdoll.pipeline.quadruped_template import TRUNK_TURN_DEG, _trunk_axis

    res = _run("quadruped")
    up = np.asarray(res.mesh.up)
    for turn, want in ((15.0, np.array([1.0, 0.0, 0.0])), (TRUNK_TURN_DEG + 15.0, None)):
        skew = Rotation.from_euler("y", turn, degrees=True).apply([1.0, 0.0, 0.0])
        got = _trunk_axis(res.mesh, up, skew)
        assert got @ (skew if want is None else want) > 0.999


def test_a_tail_lying_on_the_ground_is_no_hind_leg() -> None:
    """The sample quadruped with a long tail (radius 5 cm) that drops from its rump to the
    floor and lies 1.1 m along it: five ground contacts, of which the four legs are the
    ones whose paths drop from the body; the hind feet stay on the hind legs (0.45 m
    behind the middle), not on the tail's tip, and the tail is the template's tail (the
    old rule needed exactly four contacts and fell back to a generic skeleton)."""
    import manifold3d

    base = samples.make("quadruped")
    body = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(base.mesh.vertices, np.float32),
        tri_verts=np.asarray(base.mesh.faces, np.uint32)))
    tail = [samples._capsule((-0.7, 0.9, 0.0), (-1.1, 0.06, 0.0), 0.05, 16),
            samples._capsule((-1.1, 0.06, 0.0), (-2.2, 0.06, 0.0), 0.05, 16)]
    s = samples.Sample(samples._to_trimesh([body, *tail], 24), {}, {}, "quadruped")
    skel = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False)).skeleton
    assert skel.classification == "quadruped"
    for side in ("left", "right"):
        foot = skel.positions[skel.names.index(skel.quadruped[f"hind_{side}_foot"])]
        assert abs(float(foot[0]) + 0.45) < 0.1, (side, foot)
    tail = skel.positions[skel.names.index(skel.quadruped["tail_3"])]
    assert float(tail[0]) < -1.2  # the tail's chain runs out along the floor
