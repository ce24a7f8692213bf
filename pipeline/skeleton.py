"""Animation skeleton: joints at junctions, branch ends and bends, a root, a named tree.

Middle joints go where the curve skeleton bends more than ``options.bend_angle_deg``
(18 degrees in the report, after Au et al. 2008), found on a Douglas-Peucker
simplification so that depth noise does not count as a bend. A long limb with no bend
still gets a middle joint (an elbow or a knee) at its narrowest point in the middle third.
The root is the humanoid pelvis when the chordal axis found one, else the most central
joint (smallest length-weighted eccentricity), as in Wade and Parent 2002.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from autoragdoll.pipeline import biped_template, bone_names, classification, quadruped_template
from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.geometry import (
    RigSurface,
    closest_point,
    extent,
    is_watertight,
    segment_distance,
)
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import (
    F64,
    I64,
    ChordalAxis,
    CurveSkeleton,
    Decomposition,
    Mesh,
    Skeleton,
    frozen_array,
)

STAGE = "skeleton"
RDP_SHARE = 0.35  # simplification tolerance as a share of the branch's median radius
LONG_LIMB = 7.0  # a leaf branch longer than this many radii gets a middle joint
GROUND_SHARE = 0.15  # leaves this low (share of the height) end legs
FLEX_SEGMENT = 0.15  # with no template, trunk bones are at most this share of the axis's length
TRUNK_SHARE = 0.9  # ...on paths at least this share as long as the longest (the trunk)
TRUNK_THICK = 0.2  # ...and at least this share as thick as its thickest branch (no thin leg)
MIN_BONE = 1.0  # middle joints at least this many median radii apart along the axis
THIN_FLOOR = 0.4  # off the trunk, a branch's radius for bends and spacing: >= this x the body's
UPRIGHT_DEG = 30.0  # a single chain whose ends lie this close to the up axis stands up
BLOB = 3.0  # a branch shorter than this many radii (a head, a bump) gets no middle joint
MIDDLE = (1.0 / 3.0, 2.0 / 3.0)  # where that middle joint may go, by arc length
NARROWING = 0.1  # a waist this much thinner than the limb on both sides of it is a joint
TIP_CAP = 1.5  # a free end's cap: this many local radii before the tip
STRAIGHT = 0.25  # the stretch behind a cap is straight within this many local radii
RIM = 1.5  # ...and its cap strays at most this many local radii off the line (a rim corner)
TIP_BACK = 3.0  # a free end's direction is measured this many local radii back from its cap
CHUNK = 32_768
# Vertex-to-bone distances are compared rounded to this many digits of the mesh's size, so
# that a vertex as near to two bones binds to the same one at any scale.
TIE_DIGITS = 9
# A cut loop's ends close only if this near in 3D, as a share of the skeleton's extent: a 2D
# cycle of parts lying in front of each other (a hand over a hip) lifts to ends apart in depth.
LOOP_CLOSE_SHARE = 0.02
# Template head joints (both kinds; a quadruped's upper neck joint carries horns and frills)
HEAD_BONES = frozenset({"head", "headEnd", "head_end", "neck_2"})
HAND_BONES = frozenset(f"{side}{bone}" for side in ("left", "right") for bone in
                       ("Hand", "HandEnd", *biped_template.FINGER_BONES))
SPUR = 2.0  # a side growth reaching less than this many body radii from its junction is none
PARALLEL = 0.9  # ...as is one lying for this share of its length inside a template limb
DIGIT_MAX = 1.5  # a finger is at most this many hand lengths long
SOLID_LEGS = 0.35  # ...with legs as solid as its torso: leg_solidity at least this
SOLID_MIN_VERTICES = 4
STANDING_MIN = 1.0  # a biped's body, arms and head aside, is at least as tall as it is long
PULL_DEPTH = 1e3  # fallback inward step, in units of the surface offset, when a ray misses


@dataclass(frozen=True, slots=True)
class _Joints:
    """Joint positions, undirected bones, and each branch's joints in order."""

    positions: F64
    edges: list[tuple[int, int]]
    branch_joints: list[list[int]]
    node_joint: dict[int, int]


def run(mesh: Mesh, axis: ChordalAxis, curve: CurveSkeleton, decomposition: Decomposition, *,
        options: PipelineOptions, surface: RigSurface | None = None) -> Skeleton:
    """Build the named joint tree and bind every vertex to the bone that drives it.

    ``surface`` is the run's shared ray index over the rigged faces (built when absent). A
    biped whose body, its arms and head aside, is not taller than it is long (a shark whose
    fins the template took for legs), or whose legs are flat (a tall fish's fins, a drone's
    blades), is built again without the biped template.
    """
    skel = _build(mesh, axis, curve, decomposition, options=options, surface=surface)
    if skel.classification != "biped":
        return skel
    ratio, solid = standing_ratio(mesh, skel), leg_solidity(mesh, skel)
    if ratio < STANDING_MIN or solid < SOLID_LEGS:
        skel = _build(mesh, axis, curve, decomposition, options=options, surface=surface,
                      biped=False)
    evidence = {**skel.diagnostics["classification"], "biped_standing_ratio": ratio,
                "biped_leg_solidity": solid}
    return replace(skel, diagnostics={**skel.diagnostics, "classification": evidence})


def leg_solidity(mesh: Mesh, skel: Skeleton) -> float:
    """How round a biped's legs are against its torso: the median over its four leg bones
    of the roundness of the vertices each drives (their spread across the thinnest
    direction over that across the next, as standard deviations: a leg's is about 0.8, a
    fin's or a blade's near 0; under SOLID_MIN_VERTICES vertices, 0), over the roundness of
    those its hips, spine and chest drive together. A cut-out figure, flat all through,
    has legs as round as its torso."""
    legs = [_roundness(mesh, skel, (bone,)) for bone in
            ("leftUpperLeg", "rightUpperLeg", "leftLowerLeg", "rightLowerLeg")]
    torso = _roundness(mesh, skel, ("hips", "spine", "chest"))
    return float(np.median(legs)) / max(torso, 1e-12)


def _roundness(mesh: Mesh, skel: Skeleton, bones: tuple[str, ...]) -> float:
    """Spread across the thinnest direction over that across the next of the vertices the
    humanBones ``bones`` drive (0 under SOLID_MIN_VERTICES of them)."""
    index = {n: i for i, n in enumerate(skel.names)}
    joints = [index[skel.humanoid[b]] for b in bones if b in skel.humanoid]
    v = np.asarray(mesh.vertices, np.float64)[np.isin(np.asarray(skel.vertex_joint), joints)]
    if len(v) < SOLID_MIN_VERTICES:
        return 0.0
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(v.T)), 0.0))
    return float(spread[0] / max(spread[1], 1e-12))


def standing_ratio(mesh: Mesh, skel: Skeleton) -> float:
    """The rigged vertices' height over the longest horizontal extent of those a biped's
    arms and head do not drive (its trunk, legs and whatever else hangs from them)."""
    index = {n: i for i, n in enumerate(skel.names)}
    tops = {index[skel.humanoid[b]] for b in ("leftUpperArm", "rightUpperArm", "head")
            if b in skel.humanoid}
    parents = np.asarray(skel.parents, np.int64)
    above = np.zeros(len(parents), bool)
    for j in range(len(parents)):  # parents precede children
        above[j] = j in tops or (parents[j] >= 0 and above[parents[j]])
    rig = np.asarray(mesh.rig_mask, bool)
    keep = rig & ~above[np.asarray(skel.vertex_joint, np.int64)]
    if keep.sum() < 2:
        return float("inf")
    up = np.asarray(mesh.up, np.float64)
    verts = np.asarray(mesh.vertices, np.float64)
    v = verts[keep]
    h = v @ up
    extent = classification.longest_horizontal(v - np.outer(h, up))
    return float(np.ptp(verts[rig] @ up)) / max(extent, 1e-12)


def _build(mesh: Mesh, axis: ChordalAxis, curve: CurveSkeleton, decomposition: Decomposition,
           *, options: PipelineOptions, surface: RigSurface | None = None,
           biped: bool = True) -> Skeleton:
    """The skeleton, with the biped template tried only when ``biped``."""
    fixed = {int(n) for pair in axis.loops for n in pair}
    fixed |= {int(new) for new, old in curve.node_copies if int(old) in fixed}
    curve = straighten_tips(curve, keep=frozenset(fixed))
    template = biped_template.build(mesh, axis, curve) if biped else None
    kind = classification.classify(mesh, curve, biped_found=template is not None,
                                   loops=axis.loops)
    if kind.kind == "quadruped":
        template = quadruped_template.build(mesh, curve, loops=axis.loops)
        if template is None:  # four feet, but no two leg pairs and a head among them
            kind = classification.Classification(
                "other", {**kind.evidence, "quadruped_template": False})
    joints = _place_joints(curve, np.deg2rad(options.bend_angle_deg),
                           flexible=kind.kind == "other")
    if len(joints.positions) < 2:
        raise DegenerateSkeleton("fewer than two joints were found", stage=STAGE)
    up = np.asarray(mesh.up, np.float64)
    template_roles: dict[int, str] = {}
    if template is not None:
        joints, template_roles = _with_template(template, joints, curve)
        roles = {0: "pelvis"}
        root = 0
    else:
        roles = {joints.node_joint[n]: r for n, r in enumerate(axis.node_role)
                 if r and n in joints.node_joint}
        root = _choose_root(joints, roles, options, np.asarray(mesh.up, np.float64))
    order, parent = _tree_order(joints, root)
    names = _names(order, parent, joints.positions, roles, up)
    role_map: dict[str, str] = {}
    if template is not None:
        names, role_map = _template_names(order, names, template_roles, template, options)
    remap = {j: i for i, j in enumerate(order)}
    parents = np.array([-1 if parent[j] < 0 else remap[parent[j]] for j in order], np.int64)
    rig = surface if surface is not None else RigSurface.build(mesh)
    axis_points = np.vstack([np.asarray(b, np.float64) for b in curve.branches])
    joints = _Joints(_pull_inside(rig, joints.positions, axis_points), joints.edges,
                     joints.branch_joints, joints.node_joint)
    positions = joints.positions[order]
    vj = _vertex_joints(mesh, decomposition, joints, parent)
    vertex_joint = _renumber(vj, remap)
    diag = {
        "joints": len(order),
        "root": names[0],
        "joints_inside": float(np.mean(rig.contains(positions))) if not rig.empty else 0.0,
        "humanoid": "pelvis" in roles.values(),
        "classification": {"kind": kind.kind, **kind.evidence},
    }
    forward = None
    if template is not None:
        forward = frozen_array(template.forward, np.float64)
        diag["forward"] = {"direction": template.forward, **template.evidence}
    loops = _loop_joints(axis, curve, joints.node_joint, remap, positions)
    return Skeleton(
        names=tuple(names), parents=frozen_array(parents), positions=frozen_array(positions),
        root=0, vertex_joint=frozen_array(vertex_joint), up=frozen_array(mesh.up, np.float64),
        diagnostics=diag, loops=loops, classification=kind.kind, forward=forward,
        humanoid=role_map if kind.kind == "biped" else {},
        quadruped=role_map if kind.kind == "quadruped" else {},
    )


# ----------------------------------------------------------------------------- templates


def _with_template(tpl: biped_template.Template, generic: _Joints,
                   curve: CurveSkeleton) -> tuple[_Joints, dict[int, str]]:
    """Template joints (first, the hips at 0) plus the generic joints of every curve branch
    the template does not claim, hung from the nearest template joint; and joint -> role.
    Branches growing from the head (ears, horns, hair, antennae) add no joints: the head is
    one rigid bone, and their vertices bind to the head's chain. A finger apart from the
    others (a branch from a hand joint to a free tip) gets intermediate and distal joints at
    the phalanges' shares of its length in place of its bends."""
    k = len(tpl.bones)
    positions: list[F64] = list(tpl.positions)
    edges = [(int(p), i) for i, p in enumerate(tpl.parents.tolist()) if p >= 0]
    claimed_joint = {generic.node_joint[n] for n in tpl.claimed_nodes if n in generic.node_joint}
    new_of: dict[int, int] = {}

    def mapped(j: int) -> int:
        if j in claimed_joint:
            d = np.linalg.norm(tpl.positions - generic.positions[j], axis=1)
            return int(np.argmin(d))
        if j not in new_of:
            new_of[j] = len(positions)
            positions.append(generic.positions[j])
        return new_of[j]

    on_head = _head_growths(tpl, generic, claimed_joint, curve)
    digits = _digits(tpl, generic, claimed_joint, curve)
    branch_joints: list[list[int]] = []
    for b, chain in enumerate(generic.branch_joints):
        if b in tpl.branch_chain or b in on_head:
            branch_joints.append(list(tpl.chains[tpl.branch_chain.get(b) or on_head[b]]))
            continue
        if chain[0] in claimed_joint and chain[-1] in claimed_joint:
            branch_joints.append([])  # a parallel copy of a claimed branch
            continue
        new = [mapped(j) for j in chain]
        if b in digits:
            new = _phalanges(b, digits[b], new, curve, positions)
        edges += [(a, z) for a, z in zip(new[:-1], new[1:], strict=True) if a != z]
        branch_joints.append(new)
    node_joint = {n: new_of[j] for n, j in generic.node_joint.items() if j in new_of}
    roles = {i: tpl.bones[i] for i in range(k)}
    return _Joints(np.array(positions, np.float64), edges, branch_joints, node_joint), roles


def _head_growths(tpl: biped_template.Template, generic: _Joints, claimed: set[int],
                  curve: CurveSkeleton) -> dict[int, str]:
    """Unclaimed curve branches whose connected group attaches to the head's joints, reaches
    less than ``SPUR`` times the body's radius from where it joins (outline noise, the
    corners of a square part, a seam between rigid parts), or lies for the ``PARALLEL``
    share of its length inside the template's limbs (a copy running along one); each
    with the template chain its vertices bind to. Side growths of the hands (fingers) stay."""
    head = {i for i, b in enumerate(tpl.bones) if b in HEAD_BONES}
    hands = {i for i, b in enumerate(tpl.bones) if b in HAND_BONES}
    child = np.flatnonzero(tpl.parents >= 0)
    seg_a, seg_b = tpl.positions[tpl.parents[child]], tpl.positions[child]
    mine = sorted(tpl.branch_chain)
    if mine:
        body = cKDTree(np.vstack([np.asarray(curve.branches[b], np.float64) for b in mine]))
        body_r = np.concatenate([np.asarray(curve.branch_radius[b], np.float64) for b in mine])
    free = [b for b, ch in enumerate(generic.branch_joints) if b not in tpl.branch_chain]
    g = nx.Graph()
    for b in free:
        ch = generic.branch_joints[b]
        g.add_node(("b", b))
        for j in (ch[0], ch[-1]):
            g.add_edge(("b", b), ("c", j) if j in claimed else ("j", j))
    out: dict[int, str] = {}
    for comp in nx.connected_components(g):
        touch = [j for kind, j in comp if kind == "c"]
        near = {int(np.argmin(np.linalg.norm(tpl.positions - generic.positions[j], axis=1)))
                for j in touch}
        group = [b for kind, b in comp if kind == "b"]
        if near and near <= head:
            out.update(dict.fromkeys(group, "head"))
            continue
        if not touch or len(child) == 0 or not mine or near & hands:
            continue  # fingers are short against the palm's width, and are kept
        # each growth on its own: branches linked through joints the template does not claim
        own = nx.Graph()
        own.add_nodes_from(group)
        ends = {b: {generic.branch_joints[b][0], generic.branch_joints[b][-1]} for b in group}
        own.add_edges_from((a, b) for a in group for b in group
                           if a < b and (ends[a] & ends[b]) - claimed)
        for part in nx.connected_components(own):
            sub = sorted(part)
            at = sorted({j for b in sub for j in ends[b] if j in claimed})
            if not at:
                continue
            attach = max(_end_radius(curve, b, generic, set(at)) for b in sub)
            pts = np.vstack([np.asarray(curve.branches[b], np.float64) for b in sub])
            reach = np.linalg.norm(pts[:, None] - generic.positions[at][None], axis=2)
            depth, near_i = body.query(pts)
            inside = float(np.mean(depth < body_r[near_i]))
            if float(reach.min(axis=1).max()) < SPUR * attach or inside >= PARALLEL:
                dist = segment_distance(pts, seg_a, seg_b)
                nearest = child[np.argmin(np.median(dist, axis=0))]
                chain = next(c for c, js in tpl.chains.items() if int(nearest) in js[1:])
                out.update(dict.fromkeys(sub, chain))
    return out


def _digits(tpl: biped_template.Template, generic: _Joints, claimed: set[int],
            curve: CurveSkeleton) -> dict[int, bool]:
    """Unclaimed branches from a hand joint to a free tip no longer than ``DIGIT_MAX`` hands
    (wrist to the longest finger's tip): fingers, each with whether its tip is the branch's
    first end."""
    hands = {i for i, b in enumerate(tpl.bones) if b in HAND_BONES}
    if not hands:
        return {}
    degree = np.bincount(curve.branch_nodes.ravel(), minlength=len(curve.nodes))
    index = {b: i for i, b in enumerate(tpl.bones)}
    hand = max((float(np.linalg.norm(tpl.positions[index[f"{s}HandEnd"]]
                                     - tpl.positions[index[f"{s}Hand"]]))
                for s in ("left", "right") if f"{s}Hand" in index and f"{s}HandEnd" in index),
               default=0.0)
    out: dict[int, bool] = {}
    for b, chain in enumerate(generic.branch_joints):
        length = float(np.linalg.norm(np.diff(curve.branches[b], axis=0), axis=1).sum())
        if b in tpl.branch_chain or len(chain) < 2 or length > DIGIT_MAX * hand:
            continue
        a, z = (int(n) for n in curve.branch_nodes[b])
        for root, tip, flipped in ((chain[0], z, False), (chain[-1], a, True)):
            if root in claimed and degree[tip] == 1:
                near = int(np.argmin(np.linalg.norm(tpl.positions - generic.positions[root],
                                                    axis=1)))
                if near in hands:
                    out[b] = flipped
    return out


def _phalanges(b: int, flipped: bool, chain: list[int], curve: CurveSkeleton,
               positions: list[F64]) -> list[int]:
    """A finger's chain: its root and tip joints with new intermediate and distal joints
    (appended to ``positions``) at the phalanges' shares of the branch from the root."""
    pts = np.asarray(curve.branches[b], np.float64)
    if flipped:
        pts, chain = pts[::-1], chain[::-1]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    middle = []
    for share in biped_template.PHALANGES:
        middle.append(len(positions))
        positions.append(np.array([np.interp(share * arc[-1], arc, pts[:, d]) for d in range(3)]))
    out = [chain[0], *middle, chain[-1]]
    return out[::-1] if flipped else out


def _end_radius(curve: CurveSkeleton, b: int, generic: _Joints, touch: set[int]) -> float:
    """The curve's radius at the ends of branch ``b`` that join the template (0 if none)."""
    chain = generic.branch_joints[b]
    rad = np.asarray(curve.branch_radius[b], np.float64)
    if len(rad) == 0:
        return 0.0
    ends = [float(r) for j, r in ((chain[0], rad[0]), (chain[-1], rad[-1])) if j in touch]
    return max(ends, default=0.0)


def _template_names(order: list[int], names: list[str], roles: dict[int, str],
                    tpl: biped_template.Template,
                    options: PipelineOptions) -> tuple[list[str], dict[str, str]]:
    """Names of the template joints by ``options.bone_names`` (others keep theirs) and the
    humanBone (or quadruped role) -> joint name map."""
    standard = dict(zip(tpl.bones, tpl.standard, strict=True))
    ends = tpl.ends
    out = list(names)
    for i, j in enumerate(order):
        if j in roles:
            role = roles[j]
            out[i] = bone_names.rename(role, standard[role], options.bone_names,
                                       quadruped=tpl.kind == "quadruped")
    out = _unique(out)
    return out, {roles[j]: out[i] for i, j in enumerate(order) if j in roles and roles[j] not in ends}


def _loop_joints(axis: ChordalAxis, curve: CurveSkeleton, node_joint: dict[int, int],
                 remap: dict[int, int], positions: F64) -> tuple[tuple[int, int], ...]:
    """Final-order joint pairs closing each cut loop: every pair among the loop's two end
    nodes and the split copies of them that meet in 3D (within LOOP_CLOSE_SHARE)."""
    gap = LOOP_CLOSE_SHARE * float(np.ptp(positions, axis=0).max()) if len(positions) else 0.0
    copies: dict[int, list[int]] = {}
    for new, old in curve.node_copies:
        copies.setdefault(int(old), []).append(int(new))
    out: list[tuple[int, int]] = []
    for a, b in axis.loops:
        ends = [n for n in (a, *copies.get(a, []), b, *copies.get(b, []))
                if n in node_joint and node_joint[n] in remap]
        js = [remap[node_joint[n]] for n in ends]
        out += [(js[i], js[k]) for i in range(len(js)) for k in range(i + 1, len(js))
                if np.linalg.norm(positions[js[i]] - positions[js[k]]) <= gap]
    return tuple(out)


# ----------------------------------------------------------------------------- joints


def straighten_tips(curve: CurveSkeleton, keep: frozenset[int] = frozenset()) -> CurveSkeleton:
    """The curve with each free end's cap on its limb's line (except the ends in ``keep``:
    a cut loop's ends and their copies, whose places say where the loop closes).

    Where a limb ends in a flat or square cap, the chordal axis runs off into a corner of
    the outline, and lifting carries that corner into depth: the tip joint lands on the rim
    and the turn reads as a bend. The cap is the last ``TIP_CAP`` local radii before the
    tip (the local radius being the largest within two median radii of it); its points are
    projected onto the line through the limb's axis just before the cap, measured over
    ``TIP_BACK`` radii, where that stretch is straight (within ``STRAIGHT`` radii) and the
    cap strays at most ``RIM`` radii from the line (a rim corner, not a hook)."""
    degree = np.bincount(curve.branch_nodes.ravel(), minlength=len(curve.nodes))
    nodes = np.array(curve.nodes, np.float64)
    branches = list(curve.branches)
    for b, (a, z) in enumerate(curve.branch_nodes.tolist()):
        for end, flip in ((z, False), (a, True)):
            if degree[end] != 1 or end in keep:
                continue
            pts = np.array(branches[b], np.float64)[::-1] if flip else np.array(branches[b])
            rad = np.asarray(curve.branch_radius[b], np.float64)
            rad = rad[::-1] if flip else rad
            if len(pts) < 4 or len(rad) != len(pts):
                continue
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            to_tip = s[-1] - s
            local = float(rad[to_tip <= 2.0 * float(np.median(rad))].max())
            cap = min(TIP_CAP * local, 0.5 * float(s[-1]))
            k = int(np.flatnonzero(to_tip >= cap)[-1])
            back = np.flatnonzero(to_tip >= cap + TIP_BACK * local)
            k2 = int(back[-1]) if len(back) else 0
            d = pts[k] - pts[k2]
            n = float(np.linalg.norm(d))
            if k2 >= k or n < 1e-12 or k >= len(pts) - 1:
                continue
            d /= n
            rel = pts[k2:] - pts[k]
            off = np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)
            if off[:k - k2].max() > STRAIGHT * local or off.max() > RIM * local:
                continue  # the limb bends before its cap (a foot, a hand), or truly turns
            pts[k + 1:] = pts[k] + np.outer((pts[k + 1:] - pts[k]) @ d, d)
            nodes[end] = pts[-1]
            branches[b] = pts[::-1] if flip else pts
    return replace(curve, nodes=frozen_array(nodes, np.float64),
                   branches=tuple(frozen_array(p, np.float64) for p in branches))


def _place_joints(curve: CurveSkeleton, angle: float, *, flexible: bool = False) -> _Joints:
    """One joint per used curve node plus middle joints at bends and along long limbs;
    ``flexible`` (a body plan with no template: fish, snakes, whales) also splits the trunk's
    bones (the longest path through the axis tree) that are longer than :data:`FLEX_SEGMENT`
    of the axis's extent along its principal direction, and than the trunk is thick, evenly:
    a long straight body and tail still bend along their length. A lone chain (a tube, a
    stalk) is a limb, not a trunk: it keeps its bend and middle joints only."""
    degree = np.bincount(curve.branch_nodes.ravel(), minlength=len(curve.nodes))
    positions: list[F64] = []
    node_joint: dict[int, int] = {}
    trunk = _trunk_branches(curve) if flexible and len(curve.branches) > 1 else set()
    scale = _principal_extent(np.vstack([np.asarray(b, np.float64) for b in curve.branches]))
    floor = THIN_FLOOR * _body_radius(curve)

    def joint_of_node(n: int) -> int:
        if n not in node_joint:
            node_joint[n] = len(positions)
            positions.append(np.asarray(curve.nodes[n], np.float64))
        return node_joint[n]

    edges: list[tuple[int, int]] = []
    branch_joints: list[list[int]] = []
    for b, pts in enumerate(curve.branches):
        a, z = (int(x) for x in curve.branch_nodes[b])
        leaf = degree[a] == 1 or degree[z] == 1
        radius = np.asarray(curve.branch_radius[b])
        middle = _middle_indices(pts, radius, angle, leaf, 0.0 if b in trunk else floor)
        if b in trunk:
            gap = MIN_BONE * float(np.median(radius)) if len(radius) else 0.0
            middle = _flex_joints(pts, middle, max(FLEX_SEGMENT * scale, gap))
        chain = [joint_of_node(a)]
        for i in middle:
            chain.append(len(positions))
            positions.append(np.asarray(pts[i], np.float64))
        chain.append(joint_of_node(z))
        edges += [(chain[i], chain[i + 1]) for i in range(len(chain) - 1)]
        branch_joints.append(chain)
    return _Joints(np.array(positions, np.float64).reshape(-1, 3), edges, branch_joints,
                   node_joint)


def _middle_indices(pts: F64, radius: F64, angle: float, leaf: bool, floor: float = 0.0
                    ) -> list[int]:
    """Indices of middle joints: bends above ``angle`` and, on long limbs, one in the middle.
    Bends and spacing are measured in the branch's median radius, or ``floor`` where that is
    thinner (an antenna's wiggles are no bends); a long thin limb still gets its middle joint."""
    seg_len = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    if len(pts) < 3 or seg_len < BLOB * max(float(np.mean(radius)), 1e-12):
        return []
    scale = max(float(np.median(radius)) if len(radius) else 0.0, floor)
    keep = _rdp(pts, max(RDP_SHARE * scale, 1e-12))
    keep = _drop_gentle(pts, keep, angle)
    inner = keep[1:-1]
    if leaf:
        inner = _add_limb_middle(pts, radius, inner)
    return _spaced(pts, sorted(inner), MIN_BONE * scale)


def _body_radius(curve: CurveSkeleton) -> float:
    """The thickest branch's median radius (the body's)."""
    return max((float(np.median(r)) for r in curve.branch_radius if len(r)), default=0.0)


def _principal_extent(points: F64) -> float:
    """Extent of ``points`` (n, 3) along their principal direction: the same turned."""
    if len(points) < 2:
        return 0.0
    c = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return float(np.ptp(c @ vt[0]))


def _trunk_branches(curve: CurveSkeleton) -> set[int]:
    """Branches on a path (by arc length) through the curve skeleton's tree at least
    TRUNK_SHARE as long as its longest: the body and whatever continues it, and alike for
    each of a symmetric shape's like limbs; but not those under TRUNK_THICK as thick (by
    median radius) as the thickest such branch (a fin's rays, thin rails, a spider's or a
    crab's long thin legs: limbs, with their bends and middle joints only)."""
    g = nx.minimum_spanning_tree(biped_template.curve_graph(curve), weight="length")
    reach: dict[tuple[int, int], float] = {}  # (u, v): longest path from v away from u

    def away(u: int, v: int) -> float:
        if (u, v) not in reach:
            reach[(u, v)] = max((g.edges[v, w]["length"] + away(v, w)
                                 for w in g.neighbors(v) if w != u), default=0.0)
        return reach[(u, v)]

    through = {int(g.edges[u, v]["branch"]): away(v, u) + g.edges[u, v]["length"] + away(u, v)
               for u, v in g.edges}
    longest = max(through.values(), default=0.0)
    trunk = {b for b, length in through.items() if length >= TRUNK_SHARE * longest}
    thick = {b: float(np.median(curve.branch_radius[b])) if len(curve.branch_radius[b]) else 0.0
             for b in trunk}
    widest = max(thick.values(), default=0.0)
    return {b for b in trunk if thick[b] >= TRUNK_THICK * widest}


def _flex_joints(pts: F64, inner: list[int], step: float) -> list[int]:
    """``inner`` plus evenly spaced joints splitting every bone between them (and the branch's
    ends) that is longer than ``step``."""
    if len(pts) < 3 or step <= 0.0:
        return inner
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    ends = [0, *inner, len(pts) - 1]
    added: list[int] = []
    for a, b in zip(ends[:-1], ends[1:], strict=True):
        pieces = int(np.ceil((s[b] - s[a]) / step - 1e-9))
        for k in range(1, pieces):
            target = s[a] + (s[b] - s[a]) * k / pieces
            i = int(np.clip(np.searchsorted(s, target), a + 1, b - 1))
            if a < i < b:
                added.append(i)
    return sorted(set(inner) | set(added))


def _spaced(pts: F64, inner: list[int], gap: float) -> list[int]:
    """Drop middle joints closer than ``gap`` (by arc length) to a kept joint or an end:
    a bone shorter than the limb is thick drives too little of the mesh to be useful."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    kept: list[int] = []
    last = 0.0
    for i in inner:
        if s[i] - last >= gap and s[-1] - s[i] >= gap:
            kept.append(i)
            last = s[i]
    return kept


def _rdp(pts: F64, tol: float) -> list[int]:
    """Douglas-Peucker simplification; returns kept indices including both ends."""
    keep = {0, len(pts) - 1}
    stack = [(0, len(pts) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        seg = pts[j] - pts[i]
        rel = pts[i + 1:j] - pts[i]
        length = float(np.linalg.norm(seg))
        if length < 1e-12:
            dist = np.linalg.norm(rel, axis=1)
        else:
            dist = np.linalg.norm(np.cross(rel, seg / length), axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tol:
            m = i + 1 + k
            keep.add(m)
            stack += [(i, m), (m, j)]
    return sorted(keep)


def _turn(pts: F64, a: int, b: int, c: int) -> float:
    """Turning angle at b of the path a -> b -> c."""
    u, v = pts[b] - pts[a], pts[c] - pts[b]
    nu, nv = np.linalg.norm(u), np.linalg.norm(v)
    if nu < 1e-12 or nv < 1e-12:
        return 0.0
    return float(np.arccos(np.clip(u @ v / (nu * nv), -1.0, 1.0)))


def _drop_gentle(pts: F64, keep: list[int], angle: float) -> list[int]:
    """Remove kept interior points whose turning angle is below ``angle``, gentlest first."""
    keep = list(keep)
    while len(keep) > 2:
        turns = [_turn(pts, keep[i - 1], keep[i], keep[i + 1]) for i in range(1, len(keep) - 1)]
        k = int(np.argmin(turns))
        if turns[k] >= angle:
            break
        del keep[k + 1]
    return keep


def _add_limb_middle(pts: F64, radius: F64, inner: list[int]) -> list[int]:
    """Add an elbow/knee joint to a long straight limb at its narrowest middle point."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = s[-1]
    mean_r = max(float(np.mean(radius)), 1e-12)
    lo, hi = MIDDLE[0] * length, MIDDLE[1] * length
    if length < LONG_LIMB * mean_r or any(lo <= s[i] <= hi for i in inner):
        return inner
    window = np.flatnonzero((s >= lo) & (s <= hi))
    if len(window) == 0:
        return inner
    mid = int(window[np.argmin(np.abs(s[window] - 0.5 * length))])
    if len(radius) != len(pts):
        return [*inner, mid]
    r = radius[window]
    k = int(np.argmin(r))
    # A narrowing is a landmark only where the limb thickens again on both sides of it; on
    # a limb of even or steadily tapering width the middle is the joint.
    dip = min(float(r[:k + 1].max()), float(r[k:].max())) - float(r[k])
    return [*inner, int(window[k]) if dip >= NARROWING * float(r[k]) else mid]


# ----------------------------------------------------------------------------- tree


def _graph(joints: _Joints) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(len(joints.positions)))
    for a, b in joints.edges:
        if a != b:
            g.add_edge(a, b, length=float(np.linalg.norm(joints.positions[a] -
                                                          joints.positions[b])))
    return g


def _choose_root(joints: _Joints, roles: dict[int, str], options: PipelineOptions,
                 up: F64) -> int:
    """The pelvis when known and wanted; else, for ``pelvis``, the base of an upright chain;
    else the most central joint."""
    g = _graph(joints)
    comp = max(nx.connected_components(g), key=len)
    if options.root == "pelvis":
        for j, r in roles.items():
            if r == "pelvis":
                return j
        base = _upright_base(g.subgraph(comp), joints.positions, up)
        if base is not None:
            return base
    dist = dict(nx.all_pairs_dijkstra_path_length(g.subgraph(comp), weight="length"))
    ecc = {n: max(d.values()) for n, d in dist.items()}
    return int(min(sorted(ecc), key=lambda n: (round(ecc[n], 9), n)))


def _upright_base(g: nx.Graph, pos: F64, up: F64) -> int | None:
    """The lower end of a joint graph that is one unbranched chain standing up (its ends
    at most UPRIGHT_DEG from the up axis): a stalk or a standing tentacle is rooted at its
    base, as riggers do, not in its middle. None for anything else."""
    ends = [int(n) for n, d in g.degree if d == 1]
    if len(ends) != 2 or any(d > 2 for _, d in g.degree):
        return None
    a, b = ends
    d = pos[b] - pos[a]
    length = float(np.linalg.norm(d))
    if length <= 0.0 or abs(float(d @ up)) < np.cos(np.deg2rad(UPRIGHT_DEG)) * length:
        return None
    return a if float(pos[a] @ up) < float(pos[b] @ up) else b


def _tree_order(joints: _Joints, root: int) -> tuple[list[int], dict[int, int]]:
    """Breadth-first joint order from the root (children sorted for determinism)."""
    g = _graph(joints)
    tree = nx.bfs_tree(g, root, sort_neighbors=lambda ns: sorted(ns))
    order = list(nx.bfs_tree(tree, root, sort_neighbors=lambda ns: sorted(ns)))
    parent = {root: -1}
    for a, b in tree.edges:
        parent[b] = a
    return order, parent


def _names(order: list[int], parent: dict[int, int], pos: F64, roles: dict[int, str],
           up: F64) -> list[str]:
    """Readable, stable names: humanoid roles where known; else legN_i for limbs that reach
    the ground, limbN_i for other limbs, trunkN_i for chains that branch further."""
    children: dict[int, list[int]] = {j: [] for j in order}
    for j in order[1:]:
        children[parent[j]].append(j)
    height = pos[order] @ up
    ground = float(height.min()) + GROUND_SHARE * float(np.ptp(height))
    low = {j for j in order if not children[j] and pos[j] @ up <= ground}
    humanoid = "pelvis" in roles.values()
    names: dict[int, str] = {order[0]: roles.get(order[0], "root")}
    counters: dict[str, int] = {}
    prefix: dict[int, str] = _arm_roots(children, roles, pos) if humanoid else {}
    for j in order[1:]:
        p = parent[j]
        if j in prefix:
            pass
        elif (p != order[0] and p in prefix and roles.get(p) not in ("chest", "neck")
              and not prefix[p].startswith(("trunk", "spine")) and j == _main_child(p, children)):
            prefix[j] = prefix[p]  # a limb continues through a side branch (a spike, a thumb)
        elif p == order[0] or len(children[p]) > 1 or roles.get(p) in ("chest", "neck"):
            prefix[j] = _chain_prefix(j, children, roles, humanoid, counters, low)
        else:
            prefix[j] = prefix.get(p, "limb")
        if j in roles and roles[j] in ("pelvis", "chest", "neck"):
            names[j] = roles[j]
            continue
        base = prefix[j]
        if not children[j]:
            names[j] = f"{base}_end"
        else:
            counters[base + "#"] = counters.get(base + "#", 0) + 1
            names[j] = f"{base}_{counters[base + '#']}"
    return _unique([names[j] for j in order])


def _arm_roots(children: dict[int, list[int]], roles: dict[int, str], pos: F64) -> dict[int, str]:
    """The chest's largest child limb on each side of the figure: arm_l and arm_r."""
    chest = next((j for j, r in roles.items() if r == "chest"), None)
    if chest is None:
        return {}
    side_axis = _side_axis(pos, roles)
    best: dict[str, tuple[int, int]] = {}
    for c in children.get(chest, []):
        below = _subtree_roles(c, children, roles)
        if below & {"neck", "head"}:
            continue
        side = "l" if (pos[c] - pos[chest]) @ side_axis > 0 else "r"
        size = len(_subtree(c, children))
        if side not in best or size > best[side][0]:
            best[side] = (size, c)
    return {c: f"arm_{side}" for side, (_, c) in best.items()}


def _main_child(p: int, children: dict[int, list[int]]) -> int:
    """The child of ``p`` with the largest subtree (ties: the smallest index)."""
    return max(children[p], key=lambda c: (len(_subtree(c, children)), -c))


def _subtree(j: int, children: dict[int, list[int]]) -> list[int]:
    out, stack = [], [j]
    while stack:
        k = stack.pop()
        out.append(k)
        stack += children[k]
    return out


def _chain_prefix(j: int, children: dict[int, list[int]], roles: dict[int, str],
                  humanoid: bool, counters: dict[str, int], low: set[int]) -> str:
    """Name for the chain starting at joint ``j``."""
    below = _subtree_roles(j, children, roles)
    if humanoid:
        if "chest" in below or "neck" in below:
            return "spine"
        for role, name in (("foot_l", "leg_l"), ("foot_r", "leg_r"), ("head", "head")):
            if role in below:
                return name
    kind = "limb" if not _has_junction(j, children) else "trunk"
    if kind == "limb" and low & set(_subtree(j, children)):
        kind = "leg"
    counters[kind] = counters.get(kind, -1) + 1
    return f"{kind}{counters[kind]}"


def _subtree_roles(j: int, children: dict[int, list[int]], roles: dict[int, str]) -> set[str]:
    return {roles[k] for k in _subtree(j, children) if k in roles}


def _has_junction(j: int, children: dict[int, list[int]]) -> bool:
    return any(len(children[k]) > 1 for k in _subtree(j, children))


def _side_axis(pos: F64, roles: dict[int, str]) -> F64:
    """Unit vector from the right foot to the left foot (the figure's left)."""
    inv = {r: j for j, r in roles.items()}
    if "foot_l" in inv and "foot_r" in inv:
        d = pos[inv["foot_l"]] - pos[inv["foot_r"]]
        return np.asarray(d / max(float(np.linalg.norm(d)), 1e-12), np.float64)
    return np.array([1.0, 0.0, 0.0])


def _unique(names: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        if n in seen:
            seen[n] += 1
            n = f"{n}.{seen[n]}"
        else:
            seen[n] = 0
        out.append(n)
    return out


# ----------------------------------------------------------------------------- binding


def _vertex_joints(mesh: Mesh, decomposition: Decomposition, joints: _Joints,
                   parent: dict[int, int]) -> I64:
    """Proximal joint of the nearest bone on each vertex's branch (any bone if unassigned)."""
    bones, bone_branch = [], []
    for k, chain in enumerate(joints.branch_joints):
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            if parent.get(b) == a:
                bones.append((a, b))
            elif parent.get(a) == b:
                bones.append((b, a))
            else:
                continue
            bone_branch.append(k)
    bones_arr = np.array(bones, np.int64).reshape(-1, 2)
    head, tail = joints.positions[bones_arr[:, 0]], joints.positions[bones_arr[:, 1]]
    bb = np.array(bone_branch, np.int64)
    out = np.full(len(mesh.vertices), -1, np.int64)
    size = max(float(extent(mesh.vertices).max()), 1e-300)
    vb = decomposition.vertex_branch
    for k in np.unique(vb):
        idx = np.flatnonzero(vb == k)
        cand = np.flatnonzero(bb == k) if k >= 0 else np.arange(len(bones_arr))
        if len(cand) == 0:
            cand = np.arange(len(bones_arr))
        for s in range(0, len(idx), CHUNK):
            part = idx[s:s + CHUNK]
            d = np.round(segment_distance(mesh.vertices[part], head[cand], tail[cand]) / size,
                         TIE_DIGITS)
            out[part] = bones_arr[cand[np.argmin(d, axis=1)], 0]
    return out


def _renumber(vj: I64, remap: dict[int, int]) -> I64:
    """``[remap[j] for j in vj]`` as an int64 array (KeyError for a joint not in ``remap``)."""
    if len(vj) == 0:
        return vj
    lut = np.full(max(max(remap), int(vj.max())) + 1, -1, np.int64)
    lut[list(remap)] = list(remap.values())
    out = lut[vj] if int(vj.min()) >= 0 else np.full(len(vj), -1, np.int64)
    if (out < 0).any():
        raise KeyError(int(vj[np.flatnonzero(out < 0)[0]]))
    return np.asarray(out, np.int64)


def _pull_inside(surface: RigSurface, positions: F64, axis_points: F64) -> F64:
    """Move joints that lie outside a closed surface inside: to the middle of the body
    beneath their nearest surface point (a smoothed axis can cut a corner of a thin limb),
    or to the nearest inside point of the curve skeleton when that is nearer, or when the
    middle is outside too (a concave spot). A chain's end joint just past a limb's cap has
    the whole limb beneath the cap: its nearest inside axis point is at the cap, the
    middle of the limb is not."""
    rig = surface.mesh
    if surface.empty:
        return positions
    out = ~surface.contains(positions)  # cheap: the closedness check only when a joint is out
    if not out.any() or not is_watertight(len(rig.vertices), np.asarray(rig.faces, np.int64)):
        return positions
    fixed = positions.copy()
    closest, _, tri = closest_point(rig, positions[out])
    inward = -rig.face_normals[tri]
    eps = 1e-6 * float(rig.scale)
    origins = closest + eps * inward
    ray, loc = surface.first_hits(origins, inward)
    mid = closest + 0.5 * PULL_DEPTH * eps * inward
    mid[ray] = 0.5 * (closest[ray] + loc)
    inside = axis_points[surface.contains(axis_points)]
    if len(inside):
        moved = positions[out]
        d = np.linalg.norm(moved[:, None] - inside[None], axis=2)
        near = np.argmin(d, axis=1)
        axis_nearer = (d[np.arange(len(moved)), near] < np.linalg.norm(mid - moved, axis=1)) | \
            ~surface.contains(mid)
        mid[axis_nearer] = inside[near[axis_nearer]]
    fixed[np.flatnonzero(out)] = mid
    return fixed
