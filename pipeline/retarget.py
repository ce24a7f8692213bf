"""Play a humanoid clip from one glTF rig on another: humanBone maps, then world rotations.

Both rigs get a VRM humanBone map from their joint names (VRM, Mixamo, Unreal, our own
``standard`` names, and the usual Blender/Maya spellings: ``Thigh.L``, ``UpperLegL``,
``LeftUpLeg``, ``thigh_l``). A character frame (left, up, forward) is measured on each rig's
rest pose (up: glTF's +Y; left: right to left hip and shoulder; forward = left x up), so
the rigs may face any way. Per frame, each mapped limb bone of the target turns
so that it points where the source's bone points (the smallest rotation from its rest
direction, which is robust to T-pose vs A-pose), the hips, hands, feet and head copy the
source's change of world orientation, and the hips move by the source's hip motion scaled
by the ratio of hip heights. Unmapped joints keep their rest pose relative to their parent.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import pygltflib
from scipy.spatial.transform import Rotation, Slerp

from autoragdoll.pipeline.errors import RetargetFailed
from autoragdoll.pipeline.results import F64

FPS = 30.0
REQUIRED = ("hips", "spine", "head", "leftUpperLeg", "leftLowerLeg", "leftFoot",
            "rightUpperLeg", "rightLowerLeg", "rightFoot", "leftUpperArm", "leftLowerArm",
            "leftHand", "rightUpperArm", "rightLowerArm", "rightHand")
# A bone points at the first of these that both rigs map (else it copies the orientation).
AIM: dict[str, tuple[str, ...]] = {
    "spine": ("chest", "upperChest", "neck"), "chest": ("upperChest", "neck"),
    "upperChest": ("neck",), "neck": ("head",),
    **{f"{s}{b}": tuple(f"{s}{c}" for c in cs) for s in ("left", "right") for b, cs in {
        "Shoulder": ("UpperArm",), "UpperArm": ("LowerArm",), "LowerArm": ("Hand",),
        "UpperLeg": ("LowerLeg",), "LowerLeg": ("Foot",), "Foot": ("Toes",)}.items()},
}
# Joint names with the side marks removed -> humanBone without side (lower case, no
# separators; exact spellings first, then with digits dropped).
_EXACT = {"spine1": "chest", "spine2": "upperChest", "spine01": "spine", "spine02": "chest",
          "spine03": "upperChest", "neck01": "neck", "torso1": "chest"}
_BASE = {
    "hips": "hips", "hip": "hips", "pelvis": "hips", "waist": "hips",
    "spine": "spine", "abdomen": "spine", "stomach": "spine", "chest": "chest",
    "upperchest": "upperChest", "torso": "chest", "neck": "neck", "head": "head",
    "shoulder": "Shoulder", "clavicle": "Shoulder", "collar": "Shoulder",
    "upperarm": "UpperArm", "arm": "UpperArm", "humerus": "UpperArm",
    "lowerarm": "LowerArm", "forearm": "LowerArm", "ulna": "LowerArm",
    "hand": "Hand", "wrist": "Hand",
    "upperleg": "UpperLeg", "upleg": "UpperLeg", "thigh": "UpperLeg",
    "lowerleg": "LowerLeg", "leg": "LowerLeg", "calf": "LowerLeg", "shin": "LowerLeg",
    "foot": "Foot", "ankle": "Foot", "toes": "Toes", "toe": "Toes", "toebase": "Toes",
    "ball": "Toes",
}
_SIDE_PATTERNS = (
    (re.compile(r"^(left|right)[_.\s-]*", re.I), 1),
    (re.compile(r"[_.\s-](l|r|left|right)$", re.I), 1),
    (re.compile(r"(?<=[a-z0-9])(L|R)$"), 1),
    (re.compile(r"(?<=[a-z])(Left|Right)(?=[A-Z]|$)"), 1),
)


@dataclass(frozen=True, slots=True)
class Rig:
    """A glTF node hierarchy at rest.

    names : (n,) node names ("" when unnamed)
    parents : (n,) int64, -1 for scene roots
    order : node indices, parents first
    local : (n, 4, 4) float64 rest local matrices
    joints : node indices used by any skin
    """

    names: tuple[str, ...]
    parents: np.ndarray
    order: tuple[int, ...]
    local: F64
    joints: tuple[int, ...]

    def world(self, local: F64 | None = None) -> F64:
        """(..., n, 4, 4) world matrices for (..., n, 4, 4) local ones (rest by default)."""
        loc = self.local if local is None else local
        out = np.empty_like(loc)
        for i in self.order:
            p = int(self.parents[i])
            out[..., i, :, :] = loc[..., i, :, :] if p < 0 else out[..., p, :, :] @ loc[..., i, :, :]
        return out


def load_rig(doc: pygltflib.GLTF2) -> Rig:
    """The node hierarchy of a glTF document at its rest (node) transforms."""
    n = len(doc.nodes)
    parents = np.full(n, -1, np.int64)
    for i, node in enumerate(doc.nodes):
        for c in node.children or []:
            parents[c] = i
    order: list[int] = []
    seen: set[int] = set()

    def visit(i: int) -> None:
        if i in seen:
            return
        if parents[i] >= 0:
            visit(int(parents[i]))
        seen.add(i)
        order.append(i)

    for i in range(n):
        visit(i)
    local = np.stack([_node_matrix(node) for node in doc.nodes]) if n else np.zeros((0, 4, 4))
    joints = sorted({j for skin in doc.skins for j in skin.joints})
    return Rig(tuple(node.name or "" for node in doc.nodes), parents, tuple(order), local,
               tuple(joints))


def humanoid_map(rig: Rig) -> dict[str, int]:
    """VRM humanBone -> node index, from the skin joints' names (the one nearest the root
    when several match); raises RetargetFailed when a required bone is missing."""
    depth = {i: _depth(rig, i) for i in rig.joints}
    found: dict[str, int] = {}
    for i in sorted(rig.joints, key=lambda j: (depth[j], j)):
        bone = bone_of_name(rig.names[i])
        if bone is not None and bone not in found:
            found[bone] = i
    for side in ("left", "right"):  # a hand known only as the forearm's main child
        if f"{side}Hand" not in found and f"{side}LowerArm" in found:
            kids = [c for c in rig.joints if rig.parents[c] == found[f"{side}LowerArm"]]
            if kids:
                found[f"{side}Hand"] = max(kids, key=lambda c: (_subtree_size(rig, c), -c))
    missing = [b for b in REQUIRED if b not in found]
    if missing:
        raise RetargetFailed(f"the rig's joint names give no humanoid map (missing: "
                            f"{', '.join(missing)})")
    return found


def bone_of_name(name: str) -> str | None:
    """The VRM humanBone a joint name stands for, or None."""
    raw = name.split(":")[-1].split("|")[-1].strip()
    side = ""
    for pattern, group in _SIDE_PATTERNS:
        m = pattern.search(raw)
        if m:
            side = "left" if m.group(group).lower().startswith("l") else "right"
            raw = raw[:m.start()] + raw[m.end():]
            break
    key = re.sub(r"[^a-z0-9]", "", raw.lower())
    if key.startswith("mixamorig"):
        key = key[len("mixamorig"):]
    base = _EXACT.get(key) or _BASE.get(re.sub(r"\d+$", "", key))
    if base is None:
        return None
    if base[0].isupper():
        return side + base if side else None
    return None if side else base


def retarget(clip_glb: bytes, rig_glb: bytes, *, clip: str | None = None) -> bytes:
    """``rig_glb`` with the humanoid animation ``clip`` (name; the first one by default) of
    ``clip_glb`` added as a new animation of the same name."""
    src_doc = _load(clip_glb, "clip")
    dst_doc = _load(rig_glb, "rig")
    src, dst = load_rig(src_doc), load_rig(dst_doc)
    src_map, dst_map = humanoid_map(src), humanoid_map(dst)
    index = _clip_index(src_doc, clip)
    times, src_local = sample_clip(src_doc, src, index)
    rot, hips_t = transfer(src, src_map, src_local, dst, dst_map)
    name = src_doc.animations[index].name or f"clip{index}"
    return _with_animation(dst_doc, name, times, rot, dst_map["hips"], hips_t)


# ----------------------------------------------------------------------------- sampling


def sample_clip(doc: pygltflib.GLTF2, rig: Rig, index: int) -> tuple[F64, F64]:
    """Frame times (k,) at FPS over the clip and (k, n, 4, 4) local matrices per frame."""
    anim = doc.animations[index]
    tracks = []
    end = 0.0
    for ch in anim.channels:
        if ch.target.node is None or ch.target.path not in ("translation", "rotation", "scale"):
            continue
        smp = anim.samplers[ch.sampler]
        t = _accessor(doc, smp.input).reshape(-1)
        v = _accessor(doc, smp.output)
        if smp.interpolation == "CUBICSPLINE":
            v = v.reshape(len(t), 3, -1)[:, 1]
        tracks.append((int(ch.target.node), ch.target.path, t, v.reshape(len(t), -1),
                       smp.interpolation))
        end = max(end, float(t[-1]))
    times = np.arange(0.0, end + 0.5 / FPS, 1.0 / FPS) if end > 0 else np.zeros(1)
    trs = {i: list(_node_trs(node)) for i, node in enumerate(doc.nodes)}
    per: dict[int, dict[str, F64]] = {}
    for node, path, t, v, interp in tracks:
        per.setdefault(node, {})[path] = _interpolate(t, v, times, path, interp)
    local = np.broadcast_to(rig.local, (len(times), *rig.local.shape)).copy()
    for node, paths in per.items():
        tr, q, s = trs[node]
        tr_k = paths.get("translation", np.broadcast_to(tr, (len(times), 3)))
        q_k = paths.get("rotation", np.broadcast_to(q, (len(times), 4)))
        s_k = paths.get("scale", np.broadcast_to(s, (len(times), 3)))
        local[:, node] = _compose(tr_k, q_k, s_k)
    return times, local


def _interpolate(t: F64, v: F64, times: F64, path: str, interp: str) -> F64:
    clamped = np.clip(times, t[0], t[-1])
    if len(t) == 1:
        return np.repeat(v[:1], len(times), axis=0)
    if interp == "STEP":
        return np.asarray(v[np.clip(np.searchsorted(t, clamped, side="right") - 1, 0, len(t) - 1)])
    if path == "rotation":
        return np.asarray(Slerp(t, Rotation.from_quat(v))(clamped).as_quat())
    return np.stack([np.interp(clamped, t, v[:, k]) for k in range(v.shape[1])], axis=1)


# ----------------------------------------------------------------------------- transfer


def transfer(src: Rig, src_map: dict[str, int], src_local: F64, dst: Rig,
             dst_map: dict[str, int]) -> tuple[dict[int, F64], F64]:
    """Per mapped target node, (k, 4) local rotation quaternions, and the target hips'
    (k, 3) local translations."""
    k = len(src_local)
    s_rest, s_anim = src.world(), src.world(src_local)
    d_rest = dst.world()
    frame_s, frame_d = _frame(s_rest, src_map), _frame(d_rest, dst_map)
    align = frame_d @ frame_s.T
    scale = _hip_height(d_rest, dst_map, frame_d[:, 1]) / max(
        _hip_height(s_rest, src_map, frame_s[:, 1]), 1e-12)
    bone_of = {n: b for b, n in dst_map.items()}
    world = np.broadcast_to(dst.world(), (k, *dst.local.shape)).copy()
    local_out = np.broadcast_to(dst.local, (k, *dst.local.shape)).copy()
    for i in dst.order:
        p = int(dst.parents[i])
        parent_w = np.broadcast_to(np.eye(4), (k, 4, 4)) if p < 0 else world[:, p]
        w = parent_w @ dst.local[i]
        bone = bone_of.get(i)
        if bone is not None and bone in src_map:
            rest_rot, rest_scale = _rotation_scale(d_rest[i, :3, :3])
            new_rot = _target_rotation(bone, src_map, dst_map, s_rest, s_anim, d_rest, align,
                                       rest_rot)
            w = w.copy()
            w[:, :3, :3] = new_rot * rest_scale[None, None, :]
            if bone == "hips":
                move = (s_anim[:, src_map["hips"], :3, 3] - s_rest[src_map["hips"], :3, 3])
                w[:, :3, 3] = d_rest[i, :3, 3] + scale * (move @ align.T)
            local_out[:, i] = np.linalg.inv(parent_w) @ w
        world[:, i] = w
    rotations = {}
    for bone, i in dst_map.items():
        if bone in src_map:
            r, _ = _rotation_scale(local_out[:, i, :3, :3])
            rotations[i] = Rotation.from_matrix(r).as_quat()
    return rotations, local_out[:, dst_map["hips"], :3, 3]


def _target_rotation(bone: str, src_map: dict[str, int], dst_map: dict[str, int], s_rest: F64,
                     s_anim: F64, d_rest: F64, align: F64, rest_rot: F64) -> F64:
    """(k, 3, 3) world rotation of a target bone: aimed like the source bone, or turned by
    the source's change of orientation."""
    aim = next((c for c in AIM.get(bone, ()) if c in src_map and c in dst_map), None)
    a, b = src_map[bone], None if aim is None else src_map[aim]
    if aim is not None and b is not None:
        d_s = s_anim[:, b, :3, 3] - s_anim[:, a, :3, 3]
        want = _unit_rows(d_s @ align.T)
        rest = _unit_rows((d_rest[dst_map[aim], :3, 3] - d_rest[dst_map[bone], :3, 3])[None])[0]
        return np.asarray(_rotation_between(rest, want) @ rest_rot)
    r_rest, _ = _rotation_scale(s_rest[a, :3, :3])
    r_anim, _ = _rotation_scale(s_anim[:, a, :3, :3])
    delta = r_anim @ r_rest.T
    return np.asarray(align @ delta @ align.T @ rest_rot)


def _frame(world: F64, bones: dict[str, int]) -> F64:
    """(3, 3) columns left, up, forward of a rig at rest (glTF's +Y up)."""
    p = {b: world[i, :3, 3] for b, i in bones.items()}
    up = np.array([0.0, 1.0, 0.0])
    if (p["head"] - p["hips"]) @ up <= 0:
        raise RetargetFailed("the rig does not stand up along glTF's +Y")
    left = (p["leftUpperLeg"] - p["rightUpperLeg"]) + (p["leftUpperArm"] - p["rightUpperArm"])
    left = _unit_rows((left - (left @ up) * up)[None])[0]
    return np.stack([left, up, np.cross(left, up)], axis=1)


def _hip_height(world: F64, bones: dict[str, int], up: F64) -> float:
    feet = min(float(world[bones[f], :3, 3] @ up) for f in ("leftFoot", "rightFoot"))
    return float(world[bones["hips"], :3, 3] @ up) - feet


def _rotation_between(a: F64, b: F64) -> F64:
    """(k, 3, 3) smallest rotations taking unit vector ``a`` onto each row of ``b``."""
    axis = np.cross(a[None], b)
    s = np.linalg.norm(axis, axis=1)
    c = np.clip(b @ a, -1.0, 1.0)
    angle = np.arctan2(s, c)
    fallback = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], fallback)
    axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    return np.asarray(Rotation.from_rotvec(axis * angle[:, None]).as_matrix())


def _rotation_scale(m: F64) -> tuple[F64, F64]:
    """Rotation and per-axis scale of (..., 3, 3) matrices (no shear)."""
    s = np.linalg.norm(m, axis=-2)
    return m / np.maximum(s, 1e-12)[..., None, :], s


def _unit_rows(v: F64) -> F64:
    return np.asarray(v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12))


# ----------------------------------------------------------------------------- glTF I/O


def _load(data: bytes, what: str) -> pygltflib.GLTF2:
    try:
        doc = pygltflib.GLTF2.load_from_bytes(data)
    except Exception as exc:  # noqa: BLE001 - pygltflib raises many kinds
        raise RetargetFailed(f"the {what} is not a readable GLB: {exc}") from exc
    if not doc.nodes:
        raise RetargetFailed(f"the {what} has no nodes")
    return doc


def _clip_index(doc: pygltflib.GLTF2, clip: str | None) -> int:
    names = [a.name or f"clip{i}" for i, a in enumerate(doc.animations)]
    if not names:
        raise RetargetFailed("the clip file has no animations")
    if clip is None:
        return 0
    if clip not in names:
        raise RetargetFailed(f"no animation {clip!r}; the file has: {', '.join(names)}")
    return names.index(clip)


def _accessor(doc: pygltflib.GLTF2, index: int) -> F64:
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    blob = doc.binary_blob()
    if blob is None:
        raise RetargetFailed("the clip's buffers are not embedded (GLB only)")
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    kind = np.dtype({5126: "f4", 5120: "i1", 5121: "u1", 5122: "i2", 5123: "u2"}[acc.componentType])
    item = kind.itemsize * width
    stride = view.byteStride or item
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    raw = np.frombuffer(blob, np.uint8, stride * (acc.count - 1) + item, start)
    rows = np.lib.stride_tricks.as_strided(raw, (acc.count, item), (stride, 1))
    out = np.ascontiguousarray(rows).view(kind).reshape(acc.count, width).astype(np.float64)
    if acc.normalized and kind.kind in "iu":
        out = np.maximum(out / float(2 ** (8 * kind.itemsize - (kind.kind == "i")) - 1), -1.0)
    return out


def _node_trs(node: pygltflib.Node) -> tuple[F64, F64, F64]:
    if node.matrix:
        m = np.array(node.matrix, np.float64).reshape(4, 4).T
        r, s = _rotation_scale(m[:3, :3])
        return m[:3, 3], Rotation.from_matrix(r).as_quat(), s
    return (np.asarray(node.translation or (0.0, 0.0, 0.0), np.float64),
            np.asarray(node.rotation or (0.0, 0.0, 0.0, 1.0), np.float64),
            np.asarray(node.scale or (1.0, 1.0, 1.0), np.float64))


def _node_matrix(node: pygltflib.Node) -> F64:
    t, q, s = _node_trs(node)
    return np.asarray(_compose(t[None], q[None], s[None])[0], np.float64)


def _compose(t: F64, q: F64, s: F64) -> F64:
    m = np.zeros((len(t), 4, 4))
    m[:, :3, :3] = Rotation.from_quat(q).as_matrix() * s[:, None, :]
    m[:, :3, 3] = t
    m[:, 3, 3] = 1.0
    return m


def _with_animation(doc: pygltflib.GLTF2, name: str, times: F64, rotations: dict[int, F64],
                    hips: int, hips_t: F64) -> bytes:
    """The document with one more animation (LINEAR rotation channels, hips translation)."""
    blob = bytearray(doc.binary_blob() or b"")
    if not doc.buffers:
        doc.buffers.append(pygltflib.Buffer(byteLength=0))

    def add(values: F64, kind: str, bounds: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(values, np.float32).tobytes()
        doc.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob),
                                                    byteLength=len(data)))
        blob.extend(data)
        acc = pygltflib.Accessor(bufferView=len(doc.bufferViews) - 1, componentType=5126,
                                 count=len(values), type=kind)
        if bounds:
            acc.min, acc.max = [float(values.min())], [float(values.max())]
        doc.accessors.append(acc)
        return len(doc.accessors) - 1

    anim = pygltflib.Animation(name=name, samplers=[], channels=[])
    t_acc = add(times.astype(np.float64), "SCALAR", bounds=True)
    tracks = [(node, "rotation", q, "VEC4") for node, q in sorted(rotations.items())]
    tracks.append((hips, "translation", hips_t, "VEC3"))
    for node, path, values, kind in tracks:
        anim.samplers.append(pygltflib.AnimationSampler(input=t_acc, output=add(values, kind),
                                                        interpolation="LINEAR"))
        anim.channels.append(pygltflib.AnimationChannel(
            sampler=len(anim.samplers) - 1,
            target=pygltflib.AnimationChannelTarget(node=node, path=path)))
    doc.animations.append(anim)
    doc.buffers[0].byteLength = len(blob)
    doc.set_binary_blob(bytes(blob))
    return b"".join(doc.save_to_bytes())


def _depth(rig: Rig, i: int) -> int:
    d = 0
    while rig.parents[i] >= 0:
        i = int(rig.parents[i])
        d += 1
    return d


def _subtree_size(rig: Rig, i: int) -> int:
    return 1 + sum(_subtree_size(rig, int(c)) for c in np.flatnonzero(rig.parents == i))


__all__ = ["RetargetFailed", "Rig", "bone_of_name", "humanoid_map", "load_rig", "retarget",
           "sample_clip"]
