"""Merge: segments that are no rigid part of their own join their parent's body.

A segment with too few points, a body swallowed by another, or a body so short that its
parent and child bodies overlap is merged into its parent's body (its points go there).
"""

from __future__ import annotations

import numpy as np

from autoragdoll.pipeline.ragdoll.fit import Fit, near_pairs, overlap
from autoragdoll.pipeline.results import I64

# A body with more than this share of its volume inside a body it is not jointed to (or,
# for a jointed pair, more than ADJACENT_SWALLOW) is merged into its parent's body, as are
# segments with fewer than MIN_BODY_POINTS fitting points: they are no rigid part of their own.
MERGE_OVERLAP = 0.3
ADJACENT_SWALLOW = 0.9
MIN_BODY_POINTS = 24
MAX_MERGE_ROUNDS = 12
# A body whose parent and child bodies overlap by more than this share is too short to be a
# body: it merges into its parent, so the two become jointed.
BRIDGE_OVERLAP = 0.05


def swallowed(fits: list[Fit], groups: list[I64], body_parent: I64) -> set[int]:
    """Non-root bodies to merge into their parent's body (see MERGE_OVERLAP)."""
    out = {i for i, g in enumerate(groups) if len(g) < MIN_BODY_POINTS and body_parent[i] >= 0}
    adjacent = {(min(int(p), i), max(int(p), i)) for i, p in enumerate(body_parent) if p >= 0}
    for a, b in near_pairs(fits):
        if a in out or b in out:
            continue
        share = overlap(fits[a], fits[b])
        middle = _middle(body_parent, a, b)
        if middle >= 0 and body_parent[middle] >= 0 and share > BRIDGE_OVERLAP:
            out.add(middle)
            continue
        if share <= (ADJACENT_SWALLOW if (a, b) in adjacent else MERGE_OVERLAP):
            continue
        small, big = (a, b) if fits[a].volume() <= fits[b].volume() else (b, a)
        pick = small if body_parent[small] >= 0 else big
        if body_parent[pick] >= 0:
            out.add(pick)
    return out


def _middle(body_parent: I64, a: int, b: int) -> int:
    """The body between a grandparent and its grandchild (either order), else -1."""
    for x, y in ((a, b), (b, a)):
        m = int(body_parent[y])
        if m >= 0 and int(body_parent[m]) == x:
            return m
    return -1


def merge(joints: list[int], groups: list[I64], body_parent: I64,
           gone: set[int]) -> tuple[list[int], list[I64]]:
    """Hand each removed body's points to its nearest kept ancestor body."""
    target = np.arange(len(joints))
    for i in range(len(joints)):
        k = i
        while k in gone:
            k = int(body_parent[k])
        target[i] = k
    keep = [i for i in range(len(joints)) if i not in gone]
    merged = [np.concatenate([groups[k] for k in np.flatnonzero(target == i)]) for i in keep]
    return [joints[i] for i in keep], merged

