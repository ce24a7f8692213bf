"""Chain ends: the rig without the joints that only mark where a chain's last bone ends.

The skeleton stage puts a joint at the tip of every chain (``hand_end``, ``head_end``), so
that the last bone of each chain is a segment for skinning and for fitting its body. Such a
tip joint drives no vertex and owns no body. Most glTF rigs, and every reference rig of the
dev set, have none: a chain ends at its last bone's joint (Blender exports bone heads only).
This stage drops the tips after skinning and the ragdoll have used them, and re-indexes the
skin weights, the bodies and the named maps; joints closing a loop are kept.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from autoragdoll.pipeline.geometry import RigSurface
from autoragdoll.pipeline.results import I64, Ragdoll, Skeleton, SkinWeights, frozen_array


def tip_joints(skel: Skeleton) -> I64:
    """(t,) int64 indices of the chain-end joints: leaves that drive no vertex, own no body,
    close no loop and have no template role (a quadruped's toe, its ground contact, has one).
    The root is never one."""
    parents = np.asarray(skel.parents, np.int64)
    has_child = np.zeros(len(parents), bool)
    has_child[parents[parents >= 0]] = True
    keep = has_child.copy()
    keep[int(skel.root)] = True
    keep[np.asarray(skel.vertex_joint, np.int64)] = True
    for a, b in skel.loops:
        keep[[a, b]] = True
    roles = {*skel.humanoid.values(), *skel.quadruped.values()}
    keep[[i for i, n in enumerate(skel.names) if n in roles]] = True
    return np.flatnonzero(~keep).astype(np.int64)


def drop(skel: Skeleton, skin: SkinWeights, doll: Ragdoll, surface: RigSurface
         ) -> tuple[Skeleton, SkinWeights, Ragdoll]:
    """The skeleton, skin and ragdoll without the chain-end joints (see :func:`tip_joints`).

    A tip's skin weight (none is expected: tips drive nothing) goes to its parent.
    """
    tips = tip_joints(skel)
    owned = {int(b.joint) for b in doll.bodies}
    tips = np.array([t for t in tips.tolist() if t not in owned], np.int64)
    if len(tips) == 0:
        return skel, skin, doll
    parents = np.asarray(skel.parents, np.int64)
    keep = np.ones(len(parents), bool)
    keep[tips] = False
    new = np.cumsum(keep) - 1  # old index -> new index, for kept joints
    target = np.arange(len(parents))
    target[tips] = parents[tips]  # a tip's weight moves to its parent (never a tip)
    index = new[target]
    kept = np.flatnonzero(keep)
    names = tuple(skel.names[i] for i in kept)
    gone = {skel.names[i] for i in tips}
    positions = np.asarray(skel.positions, np.float64)[kept]
    diag = dict(skel.diagnostics)
    diag["joints"] = len(kept)
    diag["end_joints_dropped"] = len(tips)
    if not surface.empty:
        diag["joints_inside"] = float(np.mean(surface.contains(positions)))
    out_skel = replace(
        skel, names=names,
        parents=frozen_array([-1 if p < 0 else int(new[p]) for p in parents[kept]], np.int64),
        positions=frozen_array(positions),
        vertex_joint=frozen_array(index[np.asarray(skel.vertex_joint, np.int64)], np.int64),
        diagnostics=diag,
        loops=tuple((int(new[a]), int(new[b])) for a, b in skel.loops),
        humanoid={k: v for k, v in skel.humanoid.items() if v not in gone},
        quadruped={k: v for k, v in skel.quadruped.items() if v not in gone},
    )
    return out_skel, _skin(skin, index), _ragdoll(doll, new)


def _skin(skin: SkinWeights, index: I64) -> SkinWeights:
    """Weights on re-indexed joints; slots that now name the same joint are merged."""
    joints = index[np.asarray(skin.joints, np.int64)]
    weights = np.array(skin.weights, np.float64)
    k = joints.shape[1]
    for a in range(k):
        for b in range(a + 1, k):
            same = (joints[:, a] == joints[:, b]) & (weights[:, b] > 0)
            weights[same, a] += weights[same, b]
            weights[same, b] = 0.0
    joints[weights == 0.0] = 0
    return SkinWeights(joints=frozen_array(joints, np.int64), weights=frozen_array(weights))


def _ragdoll(doll: Ragdoll, new: I64) -> Ragdoll:
    """Bodies naming their joints by the new indices."""
    bodies = tuple(replace(b, joint=int(new[b.joint])) for b in doll.bodies)
    return replace(doll, bodies=bodies)
