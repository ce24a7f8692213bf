"""Body plan of a shape: biped, quadruped or other, with the evidence for it.

The evidence is measured on the lifted (3D) curve skeleton and the mesh, about the up axis,
so it does not depend on the view, on rotation about up, or on scale: the limbs (leaf
branches) and their lengths, how upright the body stands (height over its longest
horizontal extent), and how many separate leaf ends touch the ground (a leg the lifting split
off one seen behind another counts as its own contact, and so do two legs whose feet touch,
their loop cut where they meet). A biped is a figure
whose torso the axis rebuilt and on which the biped template found two arms and two legs; a
quadruped stands on four separate ground contacts (five with a tail or trunk reaching down)
and is longer than it is tall.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

from autoragdoll.pipeline.results import F64, CurveSkeleton, Mesh

Kind = Literal["biped", "quadruped", "other"]
GROUND_ZONE = 0.12  # leaf ends this low (share of the height) touch the ground
CONTACT_APART = 0.08  # contacts closer than this share of the longest extent are one
QUADRUPED_CONTACTS = (4, 5)
QUADRUPED_UPRIGHT = 1.2  # a quadruped is at most this many times taller than long
LIMB_MIN = 0.05  # leaf branches shorter than this share of the height are not limbs


@dataclass(frozen=True, slots=True)
class Classification:
    """kind and the numbers it rests on (for diagnostics.json)."""

    kind: Kind
    evidence: dict[str, Any] = field(default_factory=dict)


def classify(mesh: Mesh, curve: CurveSkeleton, *, biped_found: bool,
             loops: tuple[tuple[int, int], ...] = ()) -> Classification:
    """Classify the shape; ``biped_found`` says whether the biped template fitted; ``loops``
    are the axis's cut cycles (its two new ends), as in :class:`ChordalAxis`."""
    up = np.asarray(mesh.up, np.float64)
    verts = np.asarray(mesh.vertices, np.float64)
    if np.asarray(mesh.rig_mask, bool).any():
        verts = verts[np.asarray(mesh.rig_mask, bool)]
    h = verts @ up
    ground, height = float(h.min()), max(float(np.ptp(h)), 1e-12)
    flat = verts - np.outer(h, up)
    extent = longest_horizontal(flat)
    degree = np.bincount(curve.branch_nodes.ravel(), minlength=len(curve.nodes))
    limbs = []
    for b, (a, z) in enumerate(curve.branch_nodes.tolist()):
        if degree[a] == 1 or degree[z] == 1:
            length = float(np.linalg.norm(np.diff(curve.branches[b], axis=0), axis=1).sum())
            if length >= LIMB_MIN * height:
                limbs.append(length / height)
    leaves = np.flatnonzero(degree == 1)
    copies = {int(new) for new, _ in curve.node_copies}
    low = [n for n in leaves if curve.nodes[n] @ up <= ground + GROUND_ZONE * height]
    # two legs whose feet touch make a loop, cut where they meet: one end of each leg
    copies |= {int(b) for a, b in loops if int(a) in low and int(b) in low}
    contacts = _distinct(np.array([curve.nodes[n] for n in low if n not in copies],
                                  np.float64).reshape(-1, 3), CONTACT_APART * max(extent, height))
    contacts += sum(n in copies for n in low)  # a split branch's copy: a limb hidden behind
    upright = height / max(extent, 1e-12)
    evidence: dict[str, Any] = {
        "limbs": len(limbs), "limb_lengths": sorted((round(x, 4) for x in limbs), reverse=True),
        "upright_ratio": upright, "ground_contacts": contacts, "biped_template": biped_found,
    }
    kind: Kind = "other"
    if biped_found:
        kind = "biped"
    elif QUADRUPED_CONTACTS[0] <= contacts <= QUADRUPED_CONTACTS[1] and upright <= QUADRUPED_UPRIGHT:
        kind = "quadruped"
    return Classification(kind, evidence)


def longest_horizontal(flat: F64) -> float:
    """Longest extent of points (already flattened onto the ground plane) along their
    principal horizontal direction: independent of rotation about the up axis."""
    c = flat - flat.mean(axis=0)
    if len(c) < 2:
        return 0.0
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
    return float(np.ptp(c @ vt[0]))


def _distinct(points: F64, tol: float) -> int:
    """Number of clusters of points (single linkage at ``tol``)."""
    if len(points) <= 1:
        return len(points)
    return int(fcluster(linkage(points, "single"), tol, criterion="distance").max())
