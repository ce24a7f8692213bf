"""preview.glb: the MuJoCo drop of the ragdoll as a glTF animation on the skin joints.

Checked: the Khronos validator (0 errors), the animation's layout, that its channels put
every joint where the simulation did (forward kinematics of the local keys), that joints
sharing a body move rigidly, that the figure starts raised and lands, and that the option
turns it off."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import preview, samples
from autoragdoll.pipeline.export import mjcf
from autoragdoll.pipeline.export.gltf import preview_local_poses, read_json, up_rotation
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline
from autoragdoll.pipeline.results import PhysicsPreview, PipelineResult
from tests.pipeline.test_gltf_export import validate

SAMPLES = ("humanoid", "quadruped", "octopus")
FK_TOL = 1e-4  # m, float32 keys
RIGID_TOL = 1e-3  # share of the model's height


@cache
def _run(name: str) -> PipelineResult:
    return run_pipeline(samples.to_mesh(samples.make(name)))


def _motion(name: str) -> PhysicsPreview:
    motion = _run(name).physics_preview
    assert motion is not None
    return motion


@pytest.mark.parametrize("name", SAMPLES)
def test_preview_glb_is_valid_and_animates_every_joint(name: str, tmp_path: Path) -> None:
    result = _run(name)
    glb = result.artifacts["preview.glb"]
    report = validate(glb, tmp_path)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    doc = read_json(glb)
    assert "extensionsUsed" not in doc  # a recording: nothing for an engine to simulate
    (anim,) = doc["animations"]
    assert anim["name"] == "ragdoll_drop"
    joints = doc["skins"][0]["joints"]
    assert len(joints) == len(result.skeleton.names)
    targets = {(c["target"]["node"], c["target"]["path"]) for c in anim["channels"]}
    assert targets == {(j, p) for j in joints for p in ("translation", "rotation")}
    times = doc["accessors"][anim["samplers"][0]["input"]]
    frames = int(round(preview.PREVIEW_SECONDS * preview.PREVIEW_FPS)) + 1
    assert times["count"] == frames and times["max"] == [pytest.approx(preview.PREVIEW_SECONDS)]
    diag = result.diagnostics["physics_preview"]
    assert diag["finite"] and diag["warnings"] == 0


@pytest.mark.parametrize("name", SAMPLES)
def test_local_keys_reproduce_the_simulated_joint_poses(name: str) -> None:
    result = _run(name)
    skel, motion = result.skeleton, _motion(name)
    rot = up_rotation(np.asarray(result.mesh.up, np.float64))
    local_t, local_q = preview_local_poses(skel, motion, rot)
    frames, joints = local_t.shape[:2]
    world_r = np.zeros((frames, joints, 3, 3))
    world_p = np.zeros((frames, joints, 3))
    for j in range(joints):  # parents come first
        r = Rotation.from_quat(local_q[:, j].astype(np.float64)).as_matrix()
        p = int(skel.parents[j])
        if p < 0:
            world_r[:, j], world_p[:, j] = r, local_t[:, j]
        else:
            world_r[:, j] = world_r[:, p] @ r
            world_p[:, j] = world_p[:, p] + np.einsum("fik,fk->fi", world_r[:, p], local_t[:, j])
    assert np.abs(world_p - motion.positions @ rot.T).max() < FK_TOL
    want = Rotation.from_quat(motion.rotations.reshape(-1, 4)).as_matrix().reshape(world_r.shape)
    assert np.abs(world_r - rot @ want @ rot.T).max() < 1e-4


@pytest.mark.parametrize("name", SAMPLES)
def test_joints_move_with_their_bodies_and_the_figure_falls_and_lands(name: str) -> None:
    result = _run(name)
    skel, doll, motion = result.skeleton, result.ragdoll, _motion(name)
    up = np.asarray(doll.up, np.float64)
    heights = np.asarray(result.mesh.vertices) @ up
    height = float(np.ptp(heights))
    drive = np.asarray(preview.driving_bodies(doll, skel))
    assert (drive >= 0).all()
    # Joints driven by one body keep their distances (rigid), in every frame.
    for b in set(drive.tolist()):
        group = np.flatnonzero(drive == b)
        if len(group) < 2:
            continue
        d = np.linalg.norm(motion.positions[:, group, None] - motion.positions[:, None, group], axis=-1)
        assert np.abs(d - d[0]).max() < RIGID_TOL * height
    # First frame: the bind pose raised by half the height; last: down near the floor.
    bind = np.asarray(skel.positions, np.float64)
    lift = motion.positions[0] - bind
    # ragdoll.xml writes DIGITS significant digits, and nested body offsets add their rounding
    digits_tol = 10.0 ** (1 - mjcf.DIGITS) * height
    assert np.allclose(lift, preview.DROP_HEIGHT_SHARE * height * up, atol=digits_tol)
    start_low = float((motion.positions[0] @ up).min())
    end_low = float((motion.positions[-1] @ up).min())
    floor = float(heights.min())
    assert end_low < start_low - 0.3 * height
    assert end_low > floor - 0.05 * height


@pytest.mark.parametrize("name", SAMPLES)
def test_a_drop_at_rest_holds_its_pose_within_the_drift_bound(name: str) -> None:
    """Up to rest the frames are the full simulation's; the held ones stay within
    REST_DRIFT_SHARE of the height of where the full simulation goes on to."""
    result = _run(name)
    motion = _motion(name)
    full = preview.run(result.mesh, result.skeleton, result.ragdoll, rest_share=0.0,
                       model_xml=result.artifacts["ragdoll.xml"])
    assert full.diagnostics["rest_time"] is None
    rest = motion.diagnostics["rest_time"]
    if rest is None:
        assert np.array_equal(motion.positions, full.positions)
        return
    k = int(round(rest * preview.PREVIEW_FPS))
    assert np.array_equal(motion.positions[: k + 1], full.positions[: k + 1])
    assert np.array_equal(motion.positions[k:], np.broadcast_to(motion.positions[k],
                                                                motion.positions[k:].shape))
    assert motion.diagnostics["steps"] < full.diagnostics["steps"]
    height = float(np.ptp(np.asarray(result.mesh.vertices) @ np.asarray(result.ragdoll.up)))
    drift = np.linalg.norm(motion.positions - full.positions, axis=-1).max()
    assert drift < preview.REST_DRIFT_SHARE * height


def test_a_monitor_sees_every_step_and_changes_no_state() -> None:
    """Stepping one step a call for the monitor gives the frames stepping in blocks gives."""
    result = _run("humanoid")
    motion = _motion("humanoid")
    seen: list[float] = []
    watched = preview.run(result.mesh, result.skeleton, result.ragdoll,
                          model_xml=result.artifacts["ragdoll.xml"],
                          monitor=lambda model, data: seen.append(float(data.time)))
    assert len(seen) == watched.diagnostics["steps"] == motion.diagnostics["steps"]
    assert np.all(np.diff(seen) > 0.0)
    assert np.array_equal(watched.positions, motion.positions)
    assert np.array_equal(watched.rotations, motion.rotations)
    assert watched.diagnostics == motion.diagnostics


def test_a_drop_that_settles_ends_its_simulation_early() -> None:
    """The octopus lands flat and rests within a second: the rest of the preview is held."""
    rest = _motion("octopus").diagnostics["rest_time"]
    assert rest is not None and rest < preview.PREVIEW_SECONDS - 0.5


def test_option_turns_the_preview_off() -> None:
    mesh = samples.to_mesh(samples.make("humanoid", segments=8))
    result = run_pipeline(mesh, PipelineOptions(physics_preview=False))
    assert "preview.glb" not in result.artifacts
    assert "physics_preview" not in result.timings["stages"]


def test_preview_reports_rising_progress_and_stops_when_the_hook_raises() -> None:
    s = samples.make("humanoid", segments=8)
    result = run_pipeline(samples.to_mesh(s), PipelineOptions(physics_preview=False))
    seen: list[float] = []
    preview.run(result.mesh, result.skeleton, result.ragdoll, progress=seen.append)
    frames = int(round(preview.PREVIEW_SECONDS * preview.PREVIEW_FPS)) + 1
    assert len(seen) == -(-frames // preview.PROGRESS_EVERY_FRAMES)
    assert seen == sorted(seen) and seen[0] == 0.0 and 0.8 < seen[-1] < 1.0

    class Stop(Exception):
        pass

    def stop_at_half(f: float) -> None:
        if f >= 0.5:
            raise Stop

    with pytest.raises(Stop):
        preview.run(result.mesh, result.skeleton, result.ragdoll, progress=stop_at_half)
