"""Geometric checks on skeletons shared by the pipeline tests (no naming assumptions)."""

from __future__ import annotations

import numpy as np

from autoragdoll.pipeline.results import Skeleton


def children(skel: Skeleton) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {i: [] for i in range(len(skel.names))}
    for j, p in enumerate(skel.parents.tolist()):
        if p >= 0:
            out[p].append(j)
    return out


def leaves(skel: Skeleton) -> list[int]:
    ch = children(skel)
    return [j for j, c in ch.items() if not c and j != skel.root]


def subtree(skel: Skeleton, j: int) -> set[int]:
    ch = children(skel)
    out, stack = set(), [j]
    while stack:
        k = stack.pop()
        out.add(k)
        stack += ch[k]
    return out


def has_spine(skel: Skeleton) -> bool:
    """Is there one tree edge with both legs on one side and the head and arms on the other?

    Legs are the two lowest leaves along the up axis, the head the highest one, arms the
    other leaves above the midpoint between the legs' and the head's heights.
    """
    lv = leaves(skel)
    if len(lv) < 3:
        return False
    h = skel.positions[lv] @ skel.up
    order = np.argsort(h)
    legs = {lv[order[0]], lv[order[1]]}
    head = lv[order[-1]]
    mid = 0.5 * (h[order[1]] + h[order[-1]])
    upper = {head} | {lv[i] for i in range(len(lv)) if h[i] > mid}
    for j in range(len(skel.names)):
        if j == skel.root:
            continue
        sub = subtree(skel, j)
        if (legs <= sub and not upper & sub) or (upper <= sub and not legs & sub):
            return True
    return False


def limb_count(skel: Skeleton) -> int:
    return len(leaves(skel))


def torso_shares(skel: Skeleton) -> dict[str, float]:
    """Heights of the hips, spine and chest joints as shares of the way up from the thigh
    joints (0) to the neck (1), read off the humanoid map."""
    up = np.asarray(skel.up, np.float64)

    def height(bone: str) -> float:
        return float(skel.positions[skel.names.index(skel.humanoid[bone])] @ up)

    thighs = 0.5 * (height("leftUpperLeg") + height("rightUpperLeg"))
    torso = height("neck") - thighs
    return {b: (height(b) - thighs) / torso for b in ("hips", "spine", "chest")}
