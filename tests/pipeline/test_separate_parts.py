"""Figures assembled from parts: nested shells, and a piece set apart by a gap in the outline."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import trimesh

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.geometry import inside_spans
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import PipelineResult
from tests.pipeline.skeleton_checks import torso_shares


def _segment(a: tuple[float, float, float], b: tuple[float, float, float],
             radius: float) -> trimesh.Trimesh:
    """A capsule of ``radius`` from a to b (outward normals)."""
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    cap = trimesh.creation.capsule(height=float(np.linalg.norm(b_ - a_)), radius=radius, count=[12, 12])
    cap.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], b_ - a_))
    cap.apply_translation(0.5 * (a_ + b_))
    return cap


@cache
def _run(extra: str) -> PipelineResult:
    """The humanoid sample, alone or with a part added (a separate body)."""
    figure = samples.make("humanoid").mesh
    parts = [figure]
    if extra == "bone":  # a thin shell nested inside the left arm, as a robot's joint mesh
        parts.append(_segment((0.25, 1.42, 0.0), (0.68, 1.42, 0.0), 0.015))
    elif extra == "coat":  # a coat: a thin-walled tube from the chest to mid-thigh
        coat = trimesh.creation.annulus(r_min=0.24, r_max=0.26, height=0.7, sections=48)
        coat.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
        parts.append(coat.apply_translation([0.0, 0.95, 0.0]))
    elif extra == "strap":  # a thin strap along the left arm's top, a slit apart from it
        ry = 1.47 + 0.045 + 0.0075  # the arm's top, the slit, half the strap
        strap = trimesh.creation.box(extents=(0.40, 0.015, 0.06)).apply_translation((0.47, ry, 0.0))
        posts = [trimesh.creation.box(extents=(0.03, ry - 1.40, 0.04)).apply_translation(
            (x, 0.5 * (ry + 1.40), 0.0)) for x in (0.285, 0.655)]
        parts = [trimesh.boolean.union([figure, strap, *posts], engine="manifold")]
    elif extra == "flap":  # the same strap fastened at the hand end only
        ry = 1.47 + 0.045 + 0.0075
        strap = trimesh.creation.box(extents=(0.40, 0.015, 0.06)).apply_translation((0.47, ry, 0.0))
        post = trimesh.creation.box(extents=(0.03, ry - 1.40, 0.04)).apply_translation(
            (0.655, 0.5 * (ry + 1.40), 0.0))
        parts = [trimesh.boolean.union([figure, strap, post], engine="manifold")]
    elif extra == "tip":  # a hand-sized piece beyond the left hand, apart from it by a gap
        end = float(figure.vertices[:, 0].max())
        parts.append(trimesh.creation.box(extents=(0.15, 0.1, 0.05)).apply_translation(
            (end + 0.03 + 0.075, 1.42, 0.0)))
    mesh = trimesh.util.concatenate(parts)
    return run_pipeline(MeshSource(mesh.export(file_type="glb"), "glb"),
                        PipelineOptions(physics_preview=False))


@pytest.mark.parametrize(("t", "entering", "spans"), [
    ([0.0, 1.0, 2.0, 3.0], [True, True, False, False], [0.0, 3.0]),  # nested
    ([0.0, 1.0, 2.0, 3.0], [True, False, True, False], [0.0, 1.0, 2.0, 3.0]),  # apart
    ([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], [True, True, False, True, False, False], [0.0, 5.0]),
    ([0.0, 1.0, 2.0, 3.0], [False, True, False, True], [0.0, 1.0, 2.0, 3.0]),  # flipped
    ([0.0, 1.0, 2.0], [True, True, False], [0.0, 1.0, 2.0]),  # open shell
])
def test_inside_spans_merge_nested_shells(t: list[float], entering: list[bool],
                                          spans: list[float]) -> None:
    """Crossings that nest (every exit closes an entry) give the spans inside the body;
    crossings that do not keep the order pairing."""
    got = inside_spans(np.array(t), np.array(entering))
    assert got.tolist() == spans


def test_a_shell_nested_in_an_arm_is_no_second_limb() -> None:
    """A ray through the arm crosses the arm, the nested shell, the shell and the arm: one
    limb, not a near and a far one, so the arm keeps its joints and its depth (the arm's
    axis is at z = 0; the gap between the arm's front and the shell's is 3 cm in front)."""
    plain, nested = _run(""), _run("bone")
    assert nested.diagnostics["lifting"]["split_branches"] == 0
    assert nested.skeleton.names == plain.skeleton.names
    for name in ("upper_arm_l", "forearm_l", "hand_l"):
        assert abs(float(nested.skeleton.positions[nested.skeleton.names.index(name)][2])) < 0.01


def test_a_fingertip_apart_from_the_hand_extends_the_hand() -> None:
    """A piece beyond the hand, parted from it by a gap in the outline, hangs from the hand's
    end, not from the chest by a second chain along the arm."""
    plain, tipped = _run(""), _run("tip")
    assert tipped.skeleton.classification == "biped"
    extra = [n for n in tipped.skeleton.names if n not in plain.skeleton.names]
    assert len(extra) <= 1, extra
    parents = dict(zip(tipped.skeleton.names, tipped.skeleton.parents, strict=True))
    for name in extra:
        assert tipped.skeleton.names[parents[name]] in ("hand_l", "forearm_l")


def test_legs_parting_at_a_coats_hem_keep_their_hips_in_the_pelvis() -> None:
    """The outline's legs part at the coat's hem (0.6 m), far below the body's crotch
    (about 0.85 m): the hip joints still sit at the figure's hips (0.90 m), the pelvis joint
    between them inside the body (not on the coat's wall), the spine's joints at their usual shares
    of the torso above it."""
    res = _run("coat")
    truth = samples.make("humanoid").joints
    sk = res.skeleton
    at = {n: sk.positions[i] for i, n in enumerate(sk.names)}
    assert sk.classification == "biped"
    for ours, true in (("thigh_l", "hip_l"), ("thigh_r", "hip_r")):
        assert np.linalg.norm(at[ours] - np.asarray(truth[true])) < 0.03, ours
    assert abs(float(at["pelvis"][2])) < 0.05 and at["pelvis"][1] >= at["thigh_l"][1] - 1e-9
    shares = torso_shares(sk)  # the coat moves no torso joint from its place
    for bone, want in (("hips", 0.1), ("spine", 0.3), ("chest", 0.5)):
        assert abs(shares[bone] - want) < 0.05, shares


def test_a_strap_along_an_arm_is_no_limb_and_no_handle() -> None:
    """A strap fastened to the arm at both ends, a slit apart from it along its length: the
    outline's loop around the slit is one limb with its thin side dropped, so no extra chain
    and no loop."""
    plain, strapped = _run(""), _run("strap")
    assert strapped.skeleton.classification == "biped"
    assert strapped.diagnostics["axis"]["cycles_cut"] == 0
    assert set(strapped.skeleton.names) <= set(plain.skeleton.names), strapped.skeleton.names


def test_an_arm_ends_at_its_hand_not_at_a_flap_lying_back_along_it() -> None:
    """A flap fastened at the hand and lying back along the arm is the longest way out along
    the axis; the arm still runs to the hand, the point farthest from the shoulder."""
    plain, flapped = _run(""), _run("flap")
    hands = [plain.skeleton.positions[plain.skeleton.names.index(n)] for n in ("hand_l", "hand_r")]
    for name in ("hand_l", "hand_r"):
        p = flapped.skeleton.positions[flapped.skeleton.names.index(name)]
        assert min(float(np.linalg.norm(p - h)) for h in hands) < 0.1, name


def test_two_feet_that_touch_are_two_ground_contacts() -> None:
    """A quadruped whose hind feet touch: the axis's loop through both hind legs is cut where
    they meet, leaving two leaf ends at one place. Counted as one contact the figure stands
    on three feet; with the loop's two ends it is a quadruped."""
    from autoragdoll.pipeline import classification, mesh_io
    from autoragdoll.pipeline.results import CurveSkeleton, frozen_array

    box = trimesh.creation.box(extents=(2.7, 1.5, 0.6)).apply_translation((0.85, 0.75, 0.0))
    mesh = mesh_io.load_mesh(box.export(file_type="obj").encode(), file_type="obj",
                             options=PipelineOptions())
    nodes = np.array([[0.0, 1.0, 0.0], [2.0, 1.0, 0.0], [-0.2, 0.0, 0.1], [0.3, 0.0, -0.1],
                      [2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [-0.5, 1.5, 0.0]])
    ends = [(0, 1), (0, 2), (0, 3), (1, 4), (1, 5), (0, 6)]
    curve = CurveSkeleton(
        nodes=frozen_array(nodes), branches=tuple(frozen_array(nodes[[a, b]]) for a, b in ends),
        branch_nodes=frozen_array(np.array(ends, np.int64)),
        branch_radius=tuple(frozen_array(np.full(2, 0.1)) for _ in ends), method="raycast")
    alone = classification.classify(mesh, curve, biped_found=False)
    cut = classification.classify(mesh, curve, biped_found=False, loops=((4, 5),))
    assert (alone.evidence["ground_contacts"], alone.kind) == (3, "other")
    assert (cut.evidence["ground_contacts"], cut.kind) == (4, "quadruped")
