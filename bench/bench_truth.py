"""Compare generated skeletons with reference rigs: glTF skins, elephant.tgf, procedural truth.

Run: ``python -m bench.bench_truth`` (``--models`` for the glTF reference rigs only; ``--bones``
adds a per-humanBone table of the named-joint error and its offset; ``--rigs A.glb B.glb ...``
scores those rigged GLBs instead of the dev set, with humanBones read off their Mixamo or
Unreal bone names; ``--no-controls`` leaves out reference joints that move no vertex and hang
from none that does, such as IK pole targets). For each
model it prints, as shares of the model's height: the mean distance from each reference joint
to our nearest bone (recall) and from each of our joints to the nearest reference bone
(precision), plus joint counts. Then, in RigNet units (shares of the longest bounding-box
side): CD-J2J, the symmetric chamfer distance between the two joint sets, and CD-J2B, the
symmetric joint-to-bone chamfer distance; the joint-count ratio (ours / reference); and the
named-joint error, the mean distance between our joint for a VRM humanBone and the reference
rig's joint for it, as a share of the height (over the bones both rigs name). Reference joints
of a skin are its bind pose: the skin's bind matrix (where the loader stands its mesh) @
inverse(inverseBindMatrix). A line per
RigNet ``*_rig.txt`` sidecar follows: the same scores against that learned rigger's own
prediction, which is no artist's rig.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib

from autoragdoll.pipeline import bind_pose, bone_names, draco, glb, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import Skeleton

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"

_SIDES = {"left": "L", "right": "R"}
# Reference humanBone maps of the dev rigs (truth data, read off each rig's own bone names and,
# for cesiumman's unnamed nodes, its skin joint order): VRM humanBone -> joint name or index.
_LIMBS_SINBAD = {"Shoulder": "Clavicle", "UpperArm": "Humerus", "LowerArm": "Ulna",
                 "Hand": "Hand", "UpperLeg": "Thigh", "LowerLeg": "Calf", "Foot": "Foot",
                 "Toes": "Toe"}
_LIMBS_ROBOT = {"Shoulder": "Shoulder", "UpperArm": "UpperArm", "LowerArm": "LowerArm",
                "Hand": "Palm2", "UpperLeg": "UpperLeg", "LowerLeg": "LowerLeg", "Foot": "Foot"}
REFERENCE_HUMANOID: dict[str, dict[str, str | int]] = {
    "sinbad.glb": {"hips": "Root", "spine": "Stomach", "chest": "Chest", "neck": "Neck",
                   "head": "Head",
                   **{f"{side}{role}": f"{bone}.{s}" for side, s in _SIDES.items()
                      for role, bone in _LIMBS_SINBAD.items()}},
    "robot_expressive.glb": {"hips": "Hips", "spine": "Abdomen", "chest": "Torso_1",
                             "neck": "Neck", "head": "Head",
                             **{f"{side}{role}": f"{bone}{s}" for side, s in _SIDES.items()
                                for role, bone in _LIMBS_ROBOT.items()}},
    "cesiumman.glb": {"hips": 0, "spine": 1, "chest": 2, "neck": 3, "head": 4,
                      "leftUpperArm": 5, "rightUpperArm": 6, "leftLowerArm": 7,
                      "rightLowerArm": 8, "leftHand": 9, "rightHand": 10,
                      "leftUpperLeg": 11, "rightUpperLeg": 12, "leftLowerLeg": 13,
                      "rightLowerLeg": 14, "leftFoot": 15, "rightFoot": 16, "leftToes": 17,
                      "rightToes": 18},
}
VRM_REQUIRED = ("hips", "spine", "head",
                *(f"{s}{b}" for s in ("left", "right")
                  for b in ("UpperLeg", "LowerLeg", "Foot", "UpperArm", "LowerArm", "Hand")))
# humanBones scored in the named-joint error (those the dev reference maps carry).
SCORED_BONES = ("hips", "spine", "chest", "neck", "head",
                *(f"{s}{b}" for s in ("left", "right")
                  for b in ("Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg",
                            "Foot", "Toes")))
TRUTH_MODELS = ("cesiumman.glb", "sinbad.glb", "robot_expressive.glb", "fox.glb",
                "riggedsimple.glb")


# Blender-style rigs (Quaternius, KayKit and many hand rigs): "<Bone>.L" / "L.<Bone>", any
# case; each humanBone's candidate names, first match wins (a wrist joint before a palm's).
_BLENDER_TORSO = {"hips": ("hips", "pelvis"), "spine": ("spine", "spine1", "abdomen"),
                  "chest": ("chest", "torso"), "neck": ("neck",), "head": ("head",)}
_BLENDER_LIMBS = {"Shoulder": ("shoulder",), "UpperArm": ("upperarm",),
                  "LowerArm": ("lowerarm", "forearm"), "Hand": ("wrist", "hand", "fist"),
                  "UpperLeg": ("upperleg", "thigh"), "LowerLeg": ("lowerleg", "downleg", "shin"),
                  "Foot": ("foot", "foor"), "Toes": ("toes", "toe")}


def _blender_reference(present: set[str]) -> dict[str, str | int]:
    """humanBone -> joint name of a Blender-style rig, or {} when a VRM-required bone (the
    spine aside: such rigs may have none between hips and chest) is missing."""
    lower = {n.lower(): n for n in sorted(present)}
    found: dict[str, str | int] = {}
    for bone, cands in _BLENDER_TORSO.items():
        hit = next((lower[c] for c in cands if c in lower), None)
        if hit is not None:
            found[bone] = hit
    for side, s in (("left", "l"), ("right", "r")):
        for bone, cands in _BLENDER_LIMBS.items():
            hit = next((lower[k] for c in cands for k in (f"{c}.{s}", f"{s}.{c}", f"{c}_{s}")
                        if k in lower), None)
            if hit is not None:
                found[side + bone] = hit
    ok = all(b in found for b in VRM_REQUIRED if b != "spine")
    return found if ok else {}


def named_reference(names: list[str | None]) -> dict[str, str | int]:
    """humanBone -> joint name, read off a rig named by the Mixamo or Unreal standard (any
    prefix before Mixamo's names, such as ``mixamorig:`` or ``mixamorig1:``), or in Blender's
    style (``UpperArm.L``)."""
    present = {n for n in names if n}
    for scheme in (bone_names.MIXAMO, bone_names.UNREAL):
        found: dict[str, str | int] = {}
        for bone in SCORED_BONES:
            want = scheme.get(bone)
            hit = [n for n in present if want and (n == want or n.endswith(":" + want))]
            if hit:
                found[bone] = hit[0]
        if all(b in found for b in VRM_REQUIRED):
            return found
    return _blender_reference(present)


def _local(node: pygltflib.Node) -> np.ndarray:
    if node.matrix:
        return np.array(node.matrix, np.float64).reshape(4, 4).T
    x, y, z, w = node.rotation or (0.0, 0.0, 0.0, 1.0)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(node.scale or (1.0, 1.0, 1.0))
    m[:3, 3] = node.translation or (0.0, 0.0, 0.0)
    return m


def skin_reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(joints (k, 3), bones (b, 2)) of every skin in a GLB, in the loaded mesh's frame."""
    joints, bones, _ = skin_reference_named(path)
    return joints, bones


def skin_reference_named(path: Path) -> tuple[np.ndarray, np.ndarray, list[str | None]]:
    """Like :func:`skin_reference`, plus each joint's node name; a joint shared by several
    skins is listed once."""
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}
    data = path.read_bytes()
    fmt = path.suffix[1:].lower()
    header = glb.read_json(data, fmt)

    def world(i: int) -> np.ndarray:
        return world(parent[i]) @ _local(g.nodes[i]) if i in parent else _local(g.nodes[i])

    def placed(skin: int) -> np.ndarray:  # where the loader stands the skin's mesh
        bind = bind_pose.bind_matrix(header, data, fmt, skin)
        return bind if bind is not None else world(next(i for i, n in enumerate(g.nodes)
                                                       if n.skin == skin))

    joints: list[np.ndarray] = []
    bones: list[tuple[int, int]] = []
    names: list[str | None] = []
    index: dict[int, int] = {}
    for s, skin in enumerate(g.skins):
        acc = g.accessors[skin.inverseBindMatrices]
        view = g.bufferViews[acc.bufferView]
        off = (view.byteOffset or 0) + (acc.byteOffset or 0)
        ibm = np.frombuffer(blob, np.float32, acc.count * 16, off).reshape(-1, 4, 4)
        pos = (placed(s) @ np.linalg.inv(ibm.transpose(0, 2, 1).astype(float)))[:, :3, 3]
        for k, j in enumerate(skin.joints):
            if j not in index:
                index[j] = len(joints)
                joints.append(pos[k])
                names.append(g.nodes[j].name)
    bones = [(index[parent[j]], index[j]) for j in index if parent.get(j) in index]
    return np.array(joints), np.array(bones, np.int64).reshape(-1, 2), names


_COMPONENT = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NORMALIZED = {5121: 255.0, 5123: 65535.0}


def _accessor(g: pygltflib.GLTF2, blob: bytes, i: int, width: int) -> np.ndarray:
    """(count, width) float array of accessor ``i`` (tightly packed or strided views)."""
    acc = g.accessors[i]
    view = g.bufferViews[acc.bufferView]
    dtype = np.dtype(_COMPONENT[acc.componentType])
    stride = view.byteStride or dtype.itemsize * width
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    raw = np.frombuffer(blob, np.uint8, stride * (acc.count - 1) + dtype.itemsize * width, start)
    rows = np.lib.stride_tricks.as_strided(raw, (acc.count, dtype.itemsize * width), (stride, 1))
    out = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width).astype(np.float64)
    return out / _NORMALIZED[acc.componentType] if acc.normalized else out


def _plain_gltf(path: Path) -> tuple[pygltflib.GLTF2, bytes]:
    """The file as pygltflib reads it, Draco-compressed primitives decoded first, and its
    binary buffer."""
    data, fmt = path.read_bytes(), path.suffix[1:].lower()
    plain, _, _ = draco.decompress(data, fmt, glb.read_json(data, fmt), max_elements=10**8)
    if plain is not data:
        g = pygltflib.GLTF2.load_from_bytes(plain)
        return g, g.binary_blob()
    g = pygltflib.GLTF2().load(str(path))
    return g, g.binary_blob()


def rig_controls(path: Path) -> set[str]:
    """Names of skin joints that move no vertex and hang from none that does: IK pole
    targets and control roots placed away from the body, which are no joint of it."""
    g, blob = _plain_gltf(path)
    moving: set[int] = set()
    for node in g.nodes:
        if node.skin is None or node.mesh is None:
            continue
        joints = g.skins[node.skin].joints
        for prim in g.meshes[node.mesh].primitives:
            a = prim.attributes
            if a.JOINTS_0 is None or a.WEIGHTS_0 is None:
                continue
            idx, w = _accessor(g, blob, a.JOINTS_0, 4), _accessor(g, blob, a.WEIGHTS_0, 4)
            moving |= {joints[int(k)] for k in np.unique(idx[w > 0]) if int(k) < len(joints)}
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}

    def drives(j: int) -> bool:
        while True:
            if j in moving:
                return True
            if j not in parent:
                return False
            j = parent[j]

    skinned = {j for skin in g.skins for j in skin.joints}
    return {str(g.nodes[j].name) for j in skinned if not drives(j)}


def tgf_reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    text = path.read_text().split("#")
    joints = np.array([[float(v) for v in ln.split()[1:4]] for ln in text[0].splitlines()
                       if ln.strip()])
    bones = np.array([[int(v) - 1 for v in ln.split()[:2]] for ln in text[1].splitlines()
                      if ln.strip()], np.int64)
    return joints, bones


def rignet_reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Joints and bones of a RigNet ``*_rig.txt`` (``joints name x y z``, ``hier parent child``)."""
    names: list[str] = []
    joints: list[list[float]] = []
    hier: list[tuple[str, str]] = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts[:1] == ["joints"]:
            names.append(parts[1])
            joints.append([float(v) for v in parts[2:5]])
        elif parts[:1] == ["hier"]:
            hier.append((parts[1], parts[2]))
    index = {n: i for i, n in enumerate(names)}
    bones = np.array([(index[a], index[b]) for a, b in hier], np.int64).reshape(-1, 2)
    return np.array(joints), bones


def prediction_table() -> list[dict[str, Any]]:
    """Scores against other auto-riggers' own output where the dev set carries it (RigNet's
    ``*_rig.txt`` sidecars: a learned rigger's prediction, not an artist's rig)."""
    rows = []
    for rig in sorted(MODELS.glob("*_rig.txt")):
        path = MODELS / rig.name.replace("_rig.txt", ".obj")
        if not path.exists():
            continue
        joints, bones = rignet_reference(rig)
        res = run_pipeline(MeshSource(path.read_bytes(), "obj"), PipelineOptions())
        v = res.mesh.vertices
        rows.append({"model": path.name, "ref_joints": len(joints),
                     "joints": len(res.skeleton.names),
                     "classification": res.skeleton.classification,
                     **rignet_scores(res.skeleton, joints, bones, float(np.ptp(v, axis=0).max()))})
    return rows


def _bone_distance(points: np.ndarray, joints: np.ndarray, bones: np.ndarray) -> np.ndarray:
    if len(bones) == 0:
        return np.linalg.norm(points[:, None] - joints[None], axis=2).min(axis=1)
    a, b = joints[bones[:, 0]], joints[bones[:, 1]]
    ab = b - a
    t = np.einsum("nmk,mk->nm", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1),
                                                                           1e-24)
    c = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - c, axis=2).min(axis=1)


def compare(skel: Skeleton, joints: np.ndarray, bones: np.ndarray, height: float) -> str:
    ours = skel.bones
    recall = _bone_distance(joints, skel.positions, ours).mean() / height
    precision = _bone_distance(skel.positions, joints, bones).mean() / height
    return (f"{len(joints):4d} ref joints {len(skel.names):4d} ours   "
            f"ref→ours {100 * recall:5.1f}%   ours→ref {100 * precision:5.1f}%")


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)


def rignet_scores(skel: Skeleton, joints: np.ndarray, bones: np.ndarray,
                  longest: float) -> dict[str, float]:
    """CD-J2J and CD-J2B over the longest bounding-box side, and the joint-count ratio."""
    ours = skel.positions
    j2j = 0.5 * (_nearest(ours, joints).mean() + _nearest(joints, ours).mean())
    j2b = 0.5 * (_bone_distance(ours, joints, bones).mean()
                 + _bone_distance(joints, ours, skel.bones).mean())
    return {"cd_j2j": float(j2j / longest), "cd_j2b": float(j2b / longest),
            "count_ratio": len(ours) / len(joints)}


def bone_offsets(skel: Skeleton, joints: np.ndarray, names: list[str | None],
                 truth: dict[str, str | int]) -> dict[str, np.ndarray]:
    """humanBone -> our joint minus the reference rig's, for the bones both rigs name."""
    ours: dict[str, str] = dict(getattr(skel, "humanoid", None) or {})
    where = {n: i for i, n in enumerate(skel.names)}
    out = {}
    for bone, ref in truth.items():
        k = ref if isinstance(ref, int) else names.index(ref)
        if bone in ours and ours[bone] in where:
            out[bone] = skel.positions[where[ours[bone]]] - joints[k]
    return out


def named_error(skel: Skeleton, joints: np.ndarray, names: list[str | None],
                truth: dict[str, str | int], height: float) -> tuple[float | None, int]:
    """Mean humanBone joint distance over the height, and how many VRM-required bones our
    skeleton names (``skel.humanoid``, humanBone -> joint name)."""
    ours: dict[str, str] = dict(getattr(skel, "humanoid", None) or {})
    required = sum(b in ours for b in VRM_REQUIRED)
    errs = [float(np.linalg.norm(d)) for d in bone_offsets(skel, joints, names, truth).values()]
    return (float(np.mean(errs)) / height if errs else None), required


def _frame(skel: Skeleton) -> np.ndarray:
    """(3, 3) rows up, forward, left of the character (forward and left zero without a front)."""
    up = np.asarray(skel.up, np.float64)
    if skel.forward is None:
        return np.stack([up, np.zeros(3), np.zeros(3)])
    fwd = np.asarray(skel.forward, np.float64)
    return np.stack([up, fwd, np.cross(up, fwd)])


def _without(joints: np.ndarray, bones: np.ndarray, names: list[str | None],
             drop: set[str]) -> tuple[np.ndarray, np.ndarray, list[str | None]]:
    """The reference rig without the named joints (and the bones that touch them)."""
    keep = np.array([n not in drop for n in names], bool)
    index = np.cumsum(keep) - 1
    ok = keep[bones[:, 0]] & keep[bones[:, 1]] if len(bones) else np.zeros(0, bool)
    return (joints[keep], index[bones[ok]].reshape(-1, 2),
            [n for n, k in zip(names, keep, strict=True) if k])


def _kept(truth: dict[str, str | int], names: list[str | None], drop: set[str]
          ) -> dict[str, str | int]:
    """The humanBone map with the dropped joints left out and joint indices renumbered as
    :func:`_without` renumbers them (a rig whose root, say, moves no vertex)."""
    keep = np.array([n not in drop for n in names], bool)
    index = np.cumsum(keep) - 1
    out: dict[str, str | int] = {}
    for bone, ref in truth.items():
        if isinstance(ref, int):
            if keep[ref]:
                out[bone] = int(index[ref])
        elif ref not in drop:
            out[bone] = ref
    return out


def truth_table(paths: list[Path] | None = None, drop_controls: bool = False
                ) -> list[dict[str, Any]]:
    """One row of scores per reference-rigged model: the dev set's, or ``paths`` (rigged GLBs;
    their humanBones are read off Mixamo or Unreal bone names). ``drop_controls`` leaves out
    the reference rig's controls (:func:`rig_controls`)."""
    rows = []
    for path in paths if paths is not None else [MODELS / n for n in TRUTH_MODELS]:
        name = path.name
        if not path.exists():
            continue
        joints, bones, names = skin_reference_named(path)
        truth = REFERENCE_HUMANOID.get(name) or named_reference(names)
        if drop_controls:
            drop = rig_controls(path)
            truth = _kept(truth, names, drop)
            joints, bones, names = _without(joints, bones, names, drop)
        res = run_pipeline(MeshSource(path.read_bytes(), path.suffix[1:]), PipelineOptions())
        v = res.mesh.vertices
        height = float(np.ptp(v @ res.mesh.up))
        row: dict[str, Any] = {"model": name, "ref_joints": len(joints),
                               "joints": len(res.skeleton.names),
                               **rignet_scores(res.skeleton, joints, bones,
                                               float(np.ptp(v, axis=0).max()))}
        row["classification"] = getattr(res.skeleton, "classification", "")
        err, req = named_error(res.skeleton, joints, names, truth, height)
        row["named_error"], row["vrm_required"] = err, req
        row["bones"] = {b: _frame(res.skeleton) @ d / height for b, d in
                        bone_offsets(res.skeleton, joints, names, truth).items()}
        rows.append(row)
    return rows


def print_truth_table(rows: list[dict[str, Any]]) -> None:
    print("| model | class | ref joints | ours | ratio | CD-J2J | CD-J2B | named err / H "
          "| VRM required |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ne = "—" if r["named_error"] is None else f"{100 * r['named_error']:.1f}%"
        print(f"| {r['model']} | {r['classification'] or '—'} | {r['ref_joints']} | "
              f"{r['joints']} | {r['count_ratio']:.2f}x | {100 * r['cd_j2j']:.2f}% | "
              f"{100 * r['cd_j2b']:.2f}% | {ne} | {r['vrm_required']}/15 |")
    if rows:
        print(f"mean CD-J2J {100 * np.mean([r['cd_j2j'] for r in rows]):.2f}%, "
              f"median ratio {np.median([r['count_ratio'] for r in rows]):.2f}x")


def print_bone_table(rows: list[dict[str, Any]]) -> None:
    """Per humanBone and model: error / H and the offset (ours - reference) / H along the
    character's up, forward and left; left and right bones are pooled by mirroring left."""
    models = [r for r in rows if r["bones"]]
    roles = list(dict.fromkeys(b.removeprefix("left").removeprefix("right")
                               for r in models for b in r["bones"]))
    print("| bone | " + " | ".join(r["model"].removesuffix(".glb") for r in models) + " |")
    print("|---|" + "---|" * len(models))
    for role in roles:
        cells = []
        for r in models:
            ds = [d * (np.array([1.0, 1.0, -1.0]) if b.startswith("left") else 1.0)
                  for b, d in r["bones"].items()
                  if b.removeprefix("left").removeprefix("right") == role]
            if not ds:
                cells.append("—")
                continue
            err = np.mean([np.linalg.norm(d) for d in ds])
            u, f, lat = 100 * np.mean(ds, axis=0)
            cells.append(f"{100 * err:.1f}% (u{u:+.1f} f{f:+.1f} out{-lat:+.1f})")
        print(f"| {role} | " + " | ".join(cells) + " |")


def main() -> None:
    args = sys.argv[1:]
    rigs = [Path(a) for a in args[args.index("--rigs") + 1:]] if "--rigs" in args else None
    rows = truth_table(rigs, drop_controls="--no-controls" in args)
    print_truth_table(rows)
    if "--bones" in sys.argv[1:]:
        print_bone_table(rows)
    if rigs is not None:
        return
    for r in prediction_table():
        print(f"against RigNet's own prediction (not an artist's rig): {r['model']} "
              f"{r['classification']}, {r['joints']} joints vs {r['ref_joints']}, "
              f"CD-J2J {100 * r['cd_j2j']:.2f}%, CD-J2B {100 * r['cd_j2b']:.2f}%")
    if "--models" in sys.argv[1:]:
        return
    for name in samples.NAMES:
        s = samples.make(name)
        t = samples.true_skeleton(s)
        res = run_pipeline(samples.to_mesh(s), PipelineOptions())
        h = float(np.ptp(res.mesh.vertices @ res.mesh.up))
        print(f"{name:22s} " + compare(res.skeleton, t.positions, t.bones, h))
    refs = {p.name: skin_reference(p) for p in sorted(MODELS.glob("*.glb"))}
    if (MODELS / "elephant.tgf").exists():
        refs["elephant.obj"] = tgf_reference(MODELS / "elephant.tgf")
    for name, (joints, bones) in refs.items():
        path = MODELS / name
        res = run_pipeline(MeshSource(path.read_bytes(), path.suffix[1:]), PipelineOptions())
        h = float(np.ptp(res.mesh.vertices @ res.mesh.up))
        print(f"{name:22s} " + compare(res.skeleton, joints, bones, h))


if __name__ == "__main__":
    main()
