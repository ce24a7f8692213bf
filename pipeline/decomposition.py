"""Decomposition: assign every rigged vertex to a curve-skeleton branch.

Uses the 2014 report's score s(v, k) = min_j | ||v - m_kj|| - l_kj |, where m_kj are the
branch's points and l_kj their distance to the primary silhouette. The report compared
every vertex with every axis point (quadratic); here each vertex only scores its
``CANDIDATES`` nearest axis points, found with a k-d tree, so cost grows as n log n.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.results import CurveSkeleton, Decomposition, Mesh, frozen_array

STAGE = "decomposition"
CANDIDATES = 24  # nearest axis points scored per vertex
CHUNK = 4_096  # vertices scored per batch: temporaries stay in cache, memory bounded


def run(mesh: Mesh, curve: CurveSkeleton) -> Decomposition:
    """Branch index and score for each vertex; -1 for vertices outside ``rig_mask``."""
    if not curve.branches:
        raise DegenerateSkeleton("no branches to decompose the mesh into", stage=STAGE)
    points = np.concatenate(curve.branches)
    radius = np.concatenate(curve.branch_radius)
    owner = np.repeat(np.arange(len(curve.branches)), [len(b) for b in curve.branches])
    tree = cKDTree(points)
    k = min(CANDIDATES, len(points))
    n = len(mesh.vertices)
    branch = np.full(n, -1, np.int64)
    score = np.full(n, np.inf)
    rigged = np.flatnonzero(mesh.rig_mask)
    for start in range(0, len(rigged), CHUNK):
        idx = rigged[start:start + CHUNK]
        dist, near = tree.query(mesh.vertices[idx], k=k)
        dist, near = dist.reshape(len(idx), k), near.reshape(len(idx), k)
        s = np.abs(dist - radius[near])
        best = np.argmin(s, axis=1)
        rows = np.arange(len(idx))
        branch[idx] = owner[near[rows, best]]
        score[idx] = s[rows, best]
    return Decomposition(vertex_branch=frozen_array(branch), score=frozen_array(score))
