"""Procedural sample figures: manifold3d unions of capsules, with their true joints.

Used by the CLI's ``sample`` command, the tests and the benchmarks. All figures are in
metres, +Y up, facing +Z, standing on y = 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import manifold3d
import numpy as np
import trimesh

from autoragdoll.pipeline.results import Mesh, Skeleton, frozen_array

Vec = tuple[float, float, float]
EDGE_PER_SEGMENT = 2.0  # longest edge = this / segments metres (0.083 m at 24 segments)


@dataclass(frozen=True, slots=True)
class Sample:
    """A procedural figure with its ground-truth joints.

    mesh : watertight trimesh.Trimesh
    joints : name -> (3,) position
    parents : name -> parent name (None for the root)
    kind : "humanoid" | "quadruped" | "many_armed"
    """

    mesh: trimesh.Trimesh
    joints: dict[str, Vec]
    parents: dict[str, str | None]
    kind: str


def _capsule(a: Vec, b: Vec, r: float, segments: int) -> manifold3d.Manifold:
    s = manifold3d.Manifold.sphere(r, segments)
    return manifold3d.Manifold.batch_hull([s.translate(a), s.translate(b)])


def _blob(points: list[Vec], r: float, segments: int) -> manifold3d.Manifold:
    s = manifold3d.Manifold.sphere(r, segments)
    return manifold3d.Manifold.batch_hull([s.translate(p) for p in points])


def _to_trimesh(parts: list[manifold3d.Manifold], segments: int) -> trimesh.Trimesh:
    """Union the parts and refine long edges so that limbs have vertices along them."""
    solid = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)
    solid = solid.refine_to_length(EDGE_PER_SEGMENT / segments)
    m = solid.to_mesh()
    mesh = trimesh.Trimesh(
        vertices=np.asarray(m.vert_properties)[:, :3], faces=np.asarray(m.tri_verts), process=False
    )
    return mesh


def _mirror(joints: dict[str, Vec]) -> dict[str, Vec]:
    """Add right-side copies (x -> -x) of every joint named ``*_l``."""
    out = dict(joints)
    for name, (x, y, z) in joints.items():
        if name.endswith("_l"):
            out[name[:-2] + "_r"] = (-x, y, z)
    return out


T_POSE_ARM: dict[str, Vec] = {
    "shoulder_l": (0.19, 1.42, 0.0), "elbow_l": (0.46, 1.42, 0.0),
    "wrist_l": (0.72, 1.42, 0.0), "hand_l": (0.82, 1.42, 0.0),
}
# Hands on hips: the arms close two holes in the outline beside the torso.
AKIMBO_ARM: dict[str, Vec] = {
    "shoulder_l": (0.19, 1.42, 0.0), "elbow_l": (0.44, 1.16, -0.04),
    "wrist_l": (0.27, 0.99, 0.0), "hand_l": (0.19, 0.97, 0.0),
}


def humanoid(segments: int = 24, *, arms: dict[str, Vec] = T_POSE_ARM) -> Sample:
    """A 1.75 m figure with a torso wider than the hips, in T-pose by default."""
    j = _mirror({
        "pelvis": (0.0, 0.95, 0.0), "chest": (0.0, 1.30, 0.0), "neck": (0.0, 1.50, 0.0),
        "head": (0.0, 1.62, 0.0), **arms, "hip_l": (0.10, 0.90, 0.0),
        "knee_l": (0.11, 0.50, 0.0), "ankle_l": (0.12, 0.09, 0.0), "toe_l": (0.12, 0.04, 0.16),
    })
    parents: dict[str, str | None] = {
        "pelvis": None, "chest": "pelvis", "neck": "chest", "head": "neck",
    }
    for s in ("_l", "_r"):
        parents.update({
            "shoulder" + s: "chest", "elbow" + s: "shoulder" + s, "wrist" + s: "elbow" + s,
            "hand" + s: "wrist" + s, "hip" + s: "pelvis", "knee" + s: "hip" + s,
            "ankle" + s: "knee" + s, "toe" + s: "ankle" + s,
        })
    n = segments
    parts = [
        _blob([(-0.11, 0.98, 0.0), (0.11, 0.98, 0.0), (-0.14, 1.38, 0.0), (0.14, 1.38, 0.0)],
              0.11, n),
        _capsule(j["chest"], j["neck"], 0.055, n),
        manifold3d.Manifold.sphere(0.11, n).translate((0.0, 1.64, 0.0)),
    ]
    for s in ("_l", "_r"):
        parts += [
            _capsule(j["shoulder" + s], j["elbow" + s], 0.05, n),
            _capsule(j["elbow" + s], j["wrist" + s], 0.042, n),
            _capsule(j["wrist" + s], j["hand" + s], 0.035, n),
            _capsule(j["hip" + s], j["knee" + s], 0.075, n),
            _capsule(j["knee" + s], j["ankle" + s], 0.058, n),
            _capsule(j["ankle" + s], j["toe" + s], 0.045, n),
        ]
    return Sample(_to_trimesh(parts, n), j, parents, "humanoid")


def quadruped(segments: int = 24) -> Sample:
    """A 1.5 m long four-legged animal, body along X, head at +X, with a tail."""
    j: dict[str, Vec] = {
        "pelvis": (-0.45, 0.95, 0.0), "chest": (0.45, 0.95, 0.0), "neck": (0.75, 1.25, 0.0),
        "head": (0.95, 1.35, 0.0), "tail": (-0.85, 0.85, 0.0),
    }
    for side, z in (("_l", 0.17), ("_r", -0.17)):
        j["hip" + side] = (-0.45, 0.85, z)
        j["hind_knee" + side] = (-0.48, 0.45, z)
        j["hind_foot" + side] = (-0.45, 0.05, z)
        j["shoulder" + side] = (0.45, 0.85, z)
        j["fore_knee" + side] = (0.47, 0.45, z)
        j["fore_foot" + side] = (0.45, 0.05, z)
    parents: dict[str, str | None] = {
        "pelvis": None, "chest": "pelvis", "neck": "chest", "head": "neck", "tail": "pelvis",
    }
    for s in ("_l", "_r"):
        parents.update({
            "hip" + s: "pelvis", "hind_knee" + s: "hip" + s, "hind_foot" + s: "hind_knee" + s,
            "shoulder" + s: "chest", "fore_knee" + s: "shoulder" + s,
            "fore_foot" + s: "fore_knee" + s,
        })
    n = segments
    parts = [
        _capsule(j["pelvis"], j["chest"], 0.2, n),
        _capsule(j["chest"], j["neck"], 0.09, n),
        _capsule(j["neck"], j["head"], 0.1, n),
        _capsule(j["pelvis"], j["tail"], 0.04, n),
    ]
    for s in ("_l", "_r"):
        parts += [
            _capsule(j["hip" + s], j["hind_knee" + s], 0.065, n),
            _capsule(j["hind_knee" + s], j["hind_foot" + s], 0.05, n),
            _capsule(j["shoulder" + s], j["fore_knee" + s], 0.065, n),
            _capsule(j["fore_knee" + s], j["fore_foot" + s], 0.05, n),
        ]
    return Sample(_to_trimesh(parts, n), j, parents, "quadruped")


def many_armed(arms: int = 8, segments: int = 24) -> Sample:
    """An octopus-like figure: a mantle with ``arms`` arms spread flat around it."""
    j: dict[str, Vec] = {"body": (0.0, 0.25, 0.0), "mantle": (0.0, 0.55, 0.0)}
    parents: dict[str, str | None] = {"body": None, "mantle": "body"}
    n = segments
    parts = [
        manifold3d.Manifold.sphere(0.2, n).translate(j["body"]),
        _capsule(j["body"], j["mantle"], 0.16, n),
    ]
    for k in range(arms):
        t = 2.0 * np.pi * k / arms
        c, s = float(np.cos(t)), float(np.sin(t))
        base: Vec = (0.18 * c, 0.15, 0.18 * s)
        mid: Vec = (0.5 * c, 0.1, 0.5 * s)
        tip: Vec = (0.85 * c, 0.06, 0.85 * s)
        j[f"arm{k}_base"], j[f"arm{k}_mid"], j[f"arm{k}_tip"] = base, mid, tip
        parents.update({f"arm{k}_base": "body", f"arm{k}_mid": f"arm{k}_base",
                        f"arm{k}_tip": f"arm{k}_mid"})
        parts += [_capsule(base, mid, 0.05, n), _capsule(mid, tip, 0.03, n)]
    return Sample(_to_trimesh(parts, n), j, parents, "many_armed")


def akimbo(segments: int = 24) -> Sample:
    """The humanoid with its hands on its hips (holes in the outline, cycles in the axis)."""
    return humanoid(segments, arms=AKIMBO_ARM)


MAKERS: dict[str, Callable[..., Sample]] = {
    "humanoid": humanoid, "quadruped": quadruped, "octopus": many_armed, "akimbo": akimbo,
}
NAMES: tuple[str, ...] = tuple(MAKERS)


def make(name: str, *, segments: int = 24) -> Sample:
    """Build the named sample figure; ``segments`` sets sphere resolution (vertex count)."""
    if name not in MAKERS:
        raise ValueError(f"unknown sample {name!r}; choose one of {', '.join(NAMES)}")
    return MAKERS[name](segments=segments)


def to_mesh(sample: Sample) -> Mesh:
    """The sample as a pipeline :class:`Mesh` (+Y up, one body, all rigged)."""
    tm = sample.mesh
    n = len(tm.vertices)
    return Mesh(
        vertices=frozen_array(tm.vertices, np.float64),
        faces=frozen_array(tm.faces, np.int64),
        normals=frozen_array(tm.vertex_normals, np.float64),
        uv=None,
        color=None,
        component=frozen_array(np.zeros(n), np.int64),
        rig_mask=frozen_array(np.ones(n), np.bool_),
        up=frozen_array([0.0, 1.0, 0.0], np.float64),
        source_format="sample",
        watertight=bool(tm.is_watertight),
    )


def true_skeleton(sample: Sample) -> Skeleton:
    """The sample's ground-truth :class:`Skeleton`, each vertex driven by its nearest bone."""
    names = _topological(sample.parents)
    index = {name: i for i, name in enumerate(names)}
    parents = np.array([index[p] if (p := sample.parents[n]) else -1 for n in names], np.int64)
    pos = np.array([sample.joints[n] for n in names], np.float64)
    child = np.flatnonzero(parents >= 0)
    a, b = pos[parents[child]], pos[child]
    v = np.asarray(sample.mesh.vertices, np.float64)
    ab = b - a
    t = np.clip(np.einsum("vbk,bk->vb", v[:, None, :] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    d = np.linalg.norm(v[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2)
    vertex_joint = parents[child][np.argmin(d, axis=1)]
    return Skeleton(
        names=tuple(names),
        parents=frozen_array(parents, np.int64),
        positions=frozen_array(pos, np.float64),
        root=0,
        vertex_joint=frozen_array(vertex_joint, np.int64),
        up=frozen_array([0.0, 1.0, 0.0], np.float64),
    )


def _topological(parents: dict[str, str | None]) -> list[str]:
    """Joint names ordered root first, every parent before its children."""
    order = [n for n, p in parents.items() if p is None]
    i = 0
    while i < len(order):
        order += [n for n, p in parents.items() if p == order[i]]
        i += 1
    return order
