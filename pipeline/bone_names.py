"""Joint names by naming standard: ours ("standard"), VRM 1.0 humanBones, Mixamo, Unreal.

Template joints are keyed by their role: a VRM humanBone ("hips", "leftUpperArm"), an end
joint ("headEnd", "leftHandEnd", "leftToesEnd", "leftFootEnd"), or a quadruped role
(listed in :mod:`autoragdoll.pipeline.quadruped_template`). Joints with no role (extra limbs:
tails on a biped, ears, props) keep their standard names under every scheme.
"""

from __future__ import annotations

from typing import Literal

BoneNames = Literal["standard", "vrm", "mixamo", "unreal"]
MIXAMO_PREFIX = "mixamorig:"

_SIDES = (("left", "Left", "l"), ("right", "Right", "r"))
_DIGIT_PARTS = {"Thumb": ("Metacarpal", "Proximal", "Distal", "End"),
                **{f: ("Proximal", "Intermediate", "Distal", "End")
                   for f in ("Index", "Middle", "Ring", "Little")}}
_MIXAMO_DIGIT = {"Thumb": "Thumb", "Index": "Index", "Middle": "Middle", "Ring": "Ring",
                 "Little": "Pinky"}
_UNREAL_DIGIT = {"Thumb": "thumb", "Index": "index", "Middle": "middle", "Ring": "ring",
                 "Little": "pinky"}
_MIXAMO_LIMBS = {"Shoulder": "Shoulder", "UpperArm": "Arm", "LowerArm": "ForeArm",
                 "Hand": "Hand",
                 **{f"{f}{part}": f"Hand{_MIXAMO_DIGIT[f]}{k}" for f, parts in _DIGIT_PARTS.items()
                    for k, part in enumerate(parts, 1)},
                 "HandEnd": "Hand_End", "UpperLeg": "UpLeg",
                 "LowerLeg": "Leg", "Foot": "Foot", "Toes": "ToeBase", "ToesEnd": "Toe_End",
                 "FootEnd": "Foot_End"}
_UNREAL_LIMBS = {"Shoulder": "clavicle", "UpperArm": "upperarm", "LowerArm": "lowerarm",
                 "Hand": "hand",
                 **{f"{f}{part}": f"{_UNREAL_DIGIT[f]}_{'end' if part == 'End' else f'0{k}'}"
                    for f, parts in _DIGIT_PARTS.items() for k, part in enumerate(parts, 1)},
                 "HandEnd": "hand_end", "UpperLeg": "thigh",
                 "LowerLeg": "calf", "Foot": "foot", "Toes": "ball", "ToesEnd": "ball_end",
                 "FootEnd": "foot_end"}
MIXAMO: dict[str, str] = {
    "hips": "Hips", "spine": "Spine", "chest": "Spine1", "upperChest": "Spine2",
    "neck": "Neck", "head": "Head", "headEnd": "HeadTop_End",
    **{f"{side}{k}": f"{cap}{v}" for side, cap, _ in _SIDES for k, v in _MIXAMO_LIMBS.items()},
}
UNREAL: dict[str, str] = {
    "hips": "pelvis", "spine": "spine_01", "chest": "spine_02", "upperChest": "spine_03",
    "neck": "neck_01", "head": "head", "headEnd": "head_end",
    **{f"{side}{k}": f"{v}_{s}" for side, _, s in _SIDES for k, v in _UNREAL_LIMBS.items()},
}


# A quadruped's back (pelvis, spine_1, spine, spine_3, chest) and neck (neck, neck_2)
# numbered in order from the pelvis, as the humanoid standards number a spine.
QUADRUPED_MIXAMO = {"spine_1": "Spine", "spine": "Spine1", "spine_3": "Spine2", "chest": "Spine3"}
QUADRUPED_UNREAL = {"spine_1": "spine_01", "spine": "spine_02", "spine_3": "spine_03",
                    "chest": "spine_04", "neck_2": "neck_02"}


def rename(role: str, standard: str, scheme: BoneNames, quadruped: bool = False) -> str:
    """The name of the joint with template ``role`` (and standard name ``standard``), on a
    quadruped's template or a biped's."""
    if scheme == "standard":
        return standard
    if scheme == "vrm":
        return role
    if scheme == "mixamo":
        table = {**MIXAMO, **QUADRUPED_MIXAMO} if quadruped else MIXAMO
        return MIXAMO_PREFIX + table.get(role, _camel(role))
    return ({**UNREAL, **QUADRUPED_UNREAL} if quadruped else UNREAL).get(role, standard)


def _camel(role: str) -> str:
    """Mixamo-style capitalised name for a role Mixamo does not define (quadruped roles)."""
    return "".join(part[:1].upper() + part[1:] for part in role.split("_"))
