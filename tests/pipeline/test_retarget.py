"""Retargeting: a walk authored on another rig, played on our rig of a different humanoid,
checked by geometry (feet alternate near the ground, hands swing against the legs, head
above the hips)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from autoragdoll.pipeline import retarget as rt
from autoragdoll.pipeline import samples
from autoragdoll.pipeline.errors import RetargetFailed
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline
from tests.conftest import SHARED_MODELS, require_shared_models
from tests.pipeline.model_runs import run_model

ROBOT = SHARED_MODELS / "robot_expressive.glb"


@functools.cache
def _sample_rig(bone_names: str) -> bytes:
    res = run_pipeline(samples.to_mesh(samples.make("humanoid")), PipelineOptions(bone_names=bone_names))
    return res.artifacts["rigged.glb"]


def _rig(target: str) -> tuple[bytes, dict[str, str]]:
    if target.startswith("sample:"):
        scheme = target.split(":", 1)[1]
        res = run_pipeline(samples.to_mesh(samples.make("humanoid")), PipelineOptions(bone_names=scheme))
        return res.artifacts["rigged.glb"], dict(res.skeleton.humanoid)
    res = run_model(target)
    return res.artifacts["rigged.glb"], dict(res.skeleton.humanoid)


@pytest.mark.parametrize("name", ["humanoid"])
@pytest.mark.parametrize("scheme", ["standard", "vrm", "mixamo", "unreal"])
def test_our_names_give_back_our_humanoid_map(name: str, scheme: str) -> None:
    """The retargeter's name-based map of our GLB is skeleton.json's humanoid map."""
    res = run_pipeline(samples.to_mesh(samples.make(name)), PipelineOptions(bone_names=scheme))
    rig = rt.load_rig(pygltflib.GLTF2.load_from_bytes(res.artifacts["rigged.glb"]))
    found = {b: rig.names[i] for b, i in rt.humanoid_map(rig).items()}
    assert found == res.skeleton.humanoid


@pytest.mark.parametrize(("joint", "bone"), [
    ("mixamorig:LeftUpLeg", "leftUpperLeg"), ("mixamorig:Spine1", "chest"),
    ("Thigh.L", "leftUpperLeg"), ("Handle.L", None), ("UpperArmR", "rightUpperArm"),
    ("calf_r", "rightLowerLeg"), ("spine_01", "spine"), ("Palm2L", None), ("Hips", "hips"),
    ("leftHand", "leftHand"), ("HeadTop_End", None), ("LeftToeBase", "leftToes"),
    ("Hand", None),  # a limb bone without a side is ambiguous
])
def test_joint_names_map_to_humanbones(joint: str, bone: str | None) -> None:
    assert rt.bone_of_name(joint) == bone


def _walk_checks(glb: bytes, clip: str) -> dict[str, float]:
    doc = pygltflib.GLTF2.load_from_bytes(glb)
    rig = rt.load_rig(doc)
    bones = rt.humanoid_map(rig)
    index = max(i for i, a in enumerate(doc.animations) if a.name == clip)
    times, local = rt.sample_clip(doc, rig, index)
    world = rig.world(local)
    pos = {b: world[:, i, :3, 3] for b, i in bones.items()}
    rest = rig.world()
    frame = rt._frame(rest, bones)
    up, fwd = frame[:, 1], frame[:, 2]
    ground = min(float(rest[bones[f], :3, 3] @ up) for f in ("leftFoot", "rightFoot"))
    height = float(rest[bones["head"], :3, 3] @ up) - ground
    feet = (pos["leftFoot"] - pos["rightFoot"]) @ fwd
    hands = (pos["leftHand"] - pos["rightHand"]) @ fwd
    lift = np.stack([(pos[f] @ up - ground) / height for f in ("leftFoot", "rightFoot")])
    return {
        "frames": float(len(times)),
        "feet_swap": float(np.sum(np.diff(np.sign(feet[np.abs(feet) > 0.02 * height])) != 0)),
        "stride": float(np.ptp(feet) / height),
        "hands_vs_feet": float(np.corrcoef(feet, hands)[0, 1]),
        "lowest_foot": float(np.max(np.min(lift, axis=0))),  # one foot is always down
        "highest_foot": float(lift.max()),
        "head_over_hips": float(np.min((pos["head"] - pos["hips"]) @ up) / height),
    }


@pytest.mark.parametrize("target", ["smpl_man_tpose.obj", "homer.obj", "sample:mixamo"])
def test_walk_from_another_rig_plays_on_our_rig(target: str) -> None:
    require_shared_models()
    rig_glb, _ = _rig(target)
    out = rt.retarget(ROBOT.read_bytes(), rig_glb, clip="Walking")
    c = _walk_checks(out, "Walking")
    source = _walk_checks(ROBOT.read_bytes(), "Walking")
    assert c["frames"] == source["frames"] >= 10
    assert c["feet_swap"] >= 2, c  # left and right foot take turns in front
    assert c["stride"] > 0.2, c
    assert c["hands_vs_feet"] < -0.5, c  # the left hand swings forward with the right foot
    # a foot stays near the ground (as near as in the source clip, whose walk nearly hops)
    assert c["lowest_foot"] < min(0.15, source["lowest_foot"] + 0.04), (c, source)
    assert c["highest_foot"] < min(0.35, source["highest_foot"] + 0.1), (c, source)
    assert c["head_over_hips"] > 0.2, c


def test_retargeted_glb_is_valid_gltf(tmp_path: Path) -> None:
    require_shared_models()
    from tests.pipeline.test_gltf_export import validate

    out = rt.retarget(ROBOT.read_bytes(), _sample_rig("standard"), clip="Walking")
    report = validate(out, tmp_path)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    doc = pygltflib.GLTF2.load_from_bytes(out)
    assert doc.animations[-1].name == "Walking"


def test_unmappable_rig_and_missing_clip_are_clear_errors() -> None:
    require_shared_models()
    fox = (SHARED_MODELS / "fox.glb").read_bytes()
    with pytest.raises(RetargetFailed, match="humanoid map"):
        rt.retarget(fox, _sample_rig("standard"))
    with pytest.raises(RetargetFailed, match="no animation 'Moonwalk'"):
        rt.retarget(ROBOT.read_bytes(), _sample_rig("standard"), clip="Moonwalk")


def test_cli_retarget_writes_the_animated_rig(tmp_path: Path) -> None:
    require_shared_models()
    from autoragdoll.service.cli import main

    rig = tmp_path / "rigged.glb"
    rig.write_bytes(_sample_rig("unreal"))
    out = tmp_path / "walk.glb"
    assert main(["retarget", str(ROBOT), str(rig), "-o", str(out), "--clip-name", "Walking"]) == 0
    c = _walk_checks(out.read_bytes(), "Walking")
    assert c["feet_swap"] >= 2 and c["hands_vs_feet"] < -0.5
    assert main(["retarget", str(ROBOT), str(rig), "-o", str(out), "--clip-name", "Nope"]) == 2
