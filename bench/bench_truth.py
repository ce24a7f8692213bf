"""Compare generated skeletons with reference rigs: glTF skins, elephant.tgf, procedural truth.

Run: ``python -m bench.bench_truth``. For each model it prints, as shares of the model's
height: the mean distance from each reference joint to our nearest bone (recall) and from
each of our joints to the nearest reference bone (precision), plus joint counts. Reference
joints of a skin are its bind pose: mesh node world matrix @ inverse(inverseBindMatrix).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import Skeleton

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"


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
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()
    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}

    def world(i: int) -> np.ndarray:
        return world(parent[i]) @ _local(g.nodes[i]) if i in parent else _local(g.nodes[i])

    joints, bones = [], []
    for s, skin in enumerate(g.skins):
        acc = g.accessors[skin.inverseBindMatrices]
        view = g.bufferViews[acc.bufferView]
        off = (view.byteOffset or 0) + (acc.byteOffset or 0)
        ibm = np.frombuffer(blob, np.float32, acc.count * 16, off).reshape(-1, 4, 4)
        mesh_node = next(i for i, n in enumerate(g.nodes) if n.skin == s)
        pos = (world(mesh_node) @ np.linalg.inv(ibm.transpose(0, 2, 1).astype(float)))[:, :3, 3]
        base = len(joints)
        index = {j: base + k for k, j in enumerate(skin.joints)}
        joints += list(pos)
        bones += [(index[parent[j]], index[j]) for j in skin.joints if parent.get(j) in index]
    return np.array(joints), np.array(bones, np.int64).reshape(-1, 2)


def tgf_reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    text = path.read_text().split("#")
    joints = np.array([[float(v) for v in ln.split()[1:4]] for ln in text[0].splitlines()
                       if ln.strip()])
    bones = np.array([[int(v) - 1 for v in ln.split()[:2]] for ln in text[1].splitlines()
                      if ln.strip()], np.int64)
    return joints, bones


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


def main() -> None:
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
