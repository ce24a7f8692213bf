"""Biped template: VRM 1.0 humanBones placed by anatomy on the lifted axis of a biped.

Input is the curve skeleton of a figure whose torso the chordal axis rebuilt
(:mod:`autoragdoll.pipeline.biped`: roles pelvis, chest, neck, head, two feet). Joints go
where riggers put them: hips at the pelvis and the legs' roots (inside the pelvis, above the
crotch where the axis's legs part), spine joints evenly spaced
from the hips to the neck, shoulders and upper arms at the arms' roots, elbows and knees at
the limb's bend (else at the anthropometric share of the limb, Drillis & Contini), wrists at
the narrowing where the hand begins, ankles where the foot widens out of the shin. The
character's forward direction comes from the toes, the knee bend and the face; its left is
``up x forward`` (VRM: facing +Z with +Y up, left is +X).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import networkx as nx
import numpy as np

from autoragdoll.pipeline import fingers
from autoragdoll.pipeline.geometry import inside_spans, rigged_faces, row_norms
from autoragdoll.pipeline.results import F64, BoolA, ChordalAxis, CurveSkeleton, Mesh

# Shares of a limb's arc length (root -> tip) where a bend may be taken as its middle joint.
BEND_WINDOW = (0.3, 0.7)
BEND_MIN_DEG = 25.0  # a turn below this is a straight limb (depth noise bends a little)
BEND_SPAN = 0.12  # the turn at a point is measured over this share of the limb on each side
# ...and the limb turns there as a whole: the chords from the limb's start to the point and on
# to its end meet at no less than this share of BEND_MIN_DEG (a kink in a straight limb's
# axis, at a sleeve or a seam between parts, turns locally but not as a whole)
BEND_CHORD_SHARE = 0.5
KNEE_SHARE = 0.5  # thigh / (thigh + shank), 0.245 / 0.491 H (ANATOMY.md)
# knees sit this many leg radii ahead of the leg's axis, toward the kneecap, as riggers set
# them (the pre-bend that tells a leg's IK which way it folds)
KNEE_FORWARD = 1.0 / 3.0
ELBOW_SHARE = 0.5  # upper arm / (upper arm + forearm): artists' rigs, median 0.49 over 18 (0.45-0.61)
WRIST_SHARE = 0.755  # (upper arm + forearm) / whole arm with hand, 0.332 / 0.44 H
WRIST_WINDOW = (0.62, 0.88)  # where a narrowing may mark the wrist, by share of the arm
WRIST_NARROW = 0.85  # the narrowing is this thin against the window's median radius
# glTF 2.0: "+Y is up ... the front of a glTF asset faces +Z". As a facing cue it weighs as
# much as toes reaching 6% of the height ahead of the ankles: geometry that tells more wins.
GLTF_UP, GLTF_FRONT = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
FORMAT_FRONT = 0.06
# The face cue (the head reaching farther ahead of the neck than behind it) is weak: hair,
# buns, hoods and helmets reach back. On 26 artist-rigged humanoids it disagreed with the
# rig's facing on 10, toes on 1 (by 0.8% of the height), so it counts a fifth as much as toes.
FACE_WEIGHT = 0.2
SPINE_SHARES = (1.0 / 3.0, 2.0 / 3.0)  # heights probed for the crotch and the legs' tops
# The torso's joints as shares of the way up from the hip joints (0) to the neck (1), as
# artists' rigs place them (Mixamo's auto-rigger puts Hips, Spine and Spine1 at 0.10, 0.28
# and 0.49; sinbad's and robot_expressive's hand rigs give chests at 0.53 and 0.51): the hips
# joint a little above the thighs, the chest (VRM's, Mixamo's Spine1) at the torso's middle.
HIPS_RISE, SPINE_RISE, CHEST_RISE = 0.1, 0.3, 0.5
CLAVICLE_RISE = 2.0 / 3.0  # where the arms' clavicles leave the spine (Mixamo's Spine2: 0.73)
HEAD_SHARE = 0.2  # the head joint (skull base) this far from the neck to the head top
HEAD_THROUGH = 0.5  # a spine axis reaching this share of the way up the head runs through it
NECK_WIDEN = 1.25  # the head begins where the neck's axis radius grows by this factor
NECK_SEARCH = 0.75  # ...looked for this share of the way from the neck to the head's top
SHOULDER_SHARE = 0.5  # the shoulder joint this far from the spine to the upper arm
TORSO_WIDTH = (0.55, 0.85)  # the spine's widest radius here: the torso's half width at the arms
ANKLE_RANGE = (0.02, 0.08)  # ankle heights considered, shares of the height above the ground
# (an adult's ankle joint is at 0.039 of the height: a foot widening out above 0.08 is a boot's
# or a trouser cuff's top, not the ankle)
ANKLE_DEFAULT = 0.05  # ankle height when the foot does not widen out of the shin
FOOT_WIDEN = 1.35  # the foot begins where the slice grows this much longer than the shin
SHIN_SLICES = (0.12, 0.25)  # heights whose slices measure the shin's length front to back
SLICES = 48
SHIN_FIT = (0.2, 0.8)  # the shin's line is fitted over these shares of the way ankle -> knee
LEG_REACH = 2.5  # vertices within this many leg radii (horizontally) belong to a foot
TOES_MIN = 1.5  # a foot longer than this many leg radii ahead of the ankle has toes
BALL_SHARE = 0.65  # the toe joint (ball) this far from the ankle to the toe tip
TOE_LEVEL = 0.35  # toe joints at this share of the ankle's height above the ground
PALM_FINGERS = 1.0  # the wrist at least this many (longest) finger lengths behind the knuckles
PHALANGES = (0.45, 0.75)  # intermediate and distal joints, shares of a finger from its root
PALM = 0.45  # the knuckles this share of the way from the wrist to the longest finger's tip
MIN_ARM = 0.12  # an arm reaches at least this share of the height from the chest
# A limb whose tip rises above its root by more than this share of its reach (30 degrees)
# is an arm only when its side has no other: T- and A-posed arms are level or lower.
RAISED_RISE = 0.5
HANGING_MIN = 0.34  # an arm whose upper part points down more than 20 degrees is held down
ARM_PROBE = (0.1, 0.3)  # ...its upper part's line: through these shares of the arm
SHOULDER_RISE = 0.3  # a held-down arm's upper arm at this share of the way chest -> neck
SHOULDER_INSET = 0.6  # ...no nearer the spine than this many torso half widths
LEG_PROBE = (0.1, 0.3)  # a leg's upper part (its radius): these shares of the leg
THIGH_FIT = (0.1, 0.4)  # the thigh's line is fitted to the axis over these shares of the leg
HIP_ABOVE_CROTCH = 0.5  # hip joints this many thigh radii above the crotch
UNDERSIDE_SPAN = 2.0  # the torso's underside holds the line inside for this many thigh radii
HIP_RISE_MAX = 6.0  # a hip joint rises above the axis's leg root by at most this many thigh radii

# Each finger's joints from the hand out (VRM humanBone suffixes; then its tip, "<finger>End").
DIGITS = {"Thumb": ("Metacarpal", "Proximal", "Distal"),
          **{f: ("Proximal", "Intermediate", "Distal") for f in ("Index", "Middle", "Ring", "Little")}}
REQUIRED = ("hips", "spine", "head", "leftUpperLeg", "leftLowerLeg", "leftFoot",
            "rightUpperLeg", "rightLowerLeg", "rightFoot", "leftUpperArm", "leftLowerArm",
            "leftHand", "rightUpperArm", "rightLowerArm", "rightHand")
# humanBone (or end joint) -> the "standard" joint name and its parent humanBone.
STANDARD: dict[str, tuple[str, str | None]] = {
    "hips": ("pelvis", None), "spine": ("spine", "hips"), "chest": ("chest", "spine"),
    "neck": ("neck", "chest"), "head": ("head", "neck"), "headEnd": ("head_end", "head"),
    **{f"{side}{bone}": (f"{name}_{s}", None if parent is None else f"{side}{parent}")
       for side, s in (("left", "l"), ("right", "r"))
       for bone, (name, parent) in {
           "Shoulder": ("shoulder", None), "UpperArm": ("upper_arm", "Shoulder"),
           "LowerArm": ("forearm", "UpperArm"), "Hand": ("hand", "LowerArm"),
           **{f"{f}{part}": (f"{f.lower()}_{part.lower()}", f"{f}{up}" if up else "Hand")
              for f, parts in DIGITS.items()
              for part, up in zip((*parts, "End"), (None, *parts), strict=True)},
           "HandEnd": ("hand_end", "Hand"), "UpperLeg": ("thigh", None),
           "LowerLeg": ("shin", "UpperLeg"), "Foot": ("foot", "LowerLeg"),
           "Toes": ("toes", "Foot"), "ToesEnd": ("toes_end", "Toes"),
           "FootEnd": ("foot_end", "Foot")}.items()},
}
END_BONES = frozenset(b for b in STANDARD if b.endswith("End"))
FINGER = ("MiddleProximal", "MiddleIntermediate", "MiddleDistal")
FINGER_BONES = frozenset(f"{f}{part}" for f, parts in DIGITS.items() for part in (*parts, "End"))


@dataclass(frozen=True, slots=True)
class Template:
    """Placed template joints and what they claim of the curve skeleton.

    bones : humanBone (or end joint, "...End") names, in parent-first order
    positions : (k, 3) float64, one per bone
    parents : (k,) int64 into ``bones``, -1 for the hips
    chains : limb name -> bone indices from the limb's parent joint to its tip
    branch_chain : curve branch index -> limb name, for every branch the template claims
    claimed_nodes : curve nodes the template replaces
    forward : (3,) float64, unit, horizontal
    evidence : forward cues and confidence, for diagnostics
    standard : the "standard" joint name of each bone
    ends : bones that are tips (no humanBone or role of their own in the maps)
    kind : "biped" or "quadruped"
    """

    bones: tuple[str, ...]
    positions: F64
    parents: np.ndarray
    chains: dict[str, list[int]]
    branch_chain: dict[int, str]
    claimed_nodes: frozenset[int]
    forward: F64
    evidence: dict[str, Any] = field(default_factory=dict)
    standard: tuple[str, ...] = ()
    ends: frozenset[str] = frozenset()
    kind: str = "biped"


@dataclass(slots=True)
class LimbPath:
    """A dense polyline over the curve skeleton with its branches and nodes."""

    points: F64
    radius: F64
    branches: list[int]
    nodes: list[int]
    node_index: list[int]  # index in ``points`` of each node

    def after_root(self) -> LimbPath:
        """The part from the second node on (a limb without its link to the torso)."""
        i = self.node_index[1] if len(self.node_index) > 1 else 0
        if i >= len(self.points) - 1:
            i = 0
        return LimbPath(self.points[i:], self.radius[i:], self.branches, self.nodes,
                     [max(0, k - i) for k in self.node_index])

    @property
    def arc(self) -> F64:
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    def at(self, s: float) -> F64:
        """Point at arc length ``s`` (clamped)."""
        arc = self.arc
        return np.array([np.interp(s, arc, self.points[:, k]) for k in range(3)])


def build(mesh: Mesh, axis: ChordalAxis, curve: CurveSkeleton) -> Template | None:
    """The biped template on ``curve``, or None when the axis found no biped torso or the
    figure lacks two arms and two legs."""
    roles = {r: n for n, r in enumerate(axis.node_role) if r}
    if not {"pelvis", "chest", "neck", "head", "foot_l", "foot_r"} <= set(roles):
        return None
    g = curve_graph(curve)
    up = np.asarray(mesh.up, np.float64)
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    if len(verts) == 0:
        verts = np.asarray(mesh.vertices, np.float64)
    heights = verts @ up
    ground, height = float(heights.min()), float(np.ptp(heights))
    try:
        spine = limb_path(g, curve, roles["pelvis"], roles["neck"])
        head = limb_path(g, curve, roles["neck"], roles["head"])
        legs = [limb_path(g, curve, roles["pelvis"], roles[f]) for f in ("foot_l", "foot_r")]
    except nx.NetworkXNoPath:
        return None
    arms = _arms(g, curve, roles, spine, head, legs, up, height)
    if arms is None:
        spine, head, arms = _neck_above_arms(g, curve, roles, spine, head, legs, up, height)
    if arms is None:
        return None
    lateral = horizontal(legs[0].after_root().points[0] - legs[1].after_root().points[0], up)
    arm_lat = horizontal(arms[0].points[-1] - arms[1].points[-1], up)
    if lateral @ arm_lat < 0:
        arm_lat = -arm_lat
    lateral = unit(lateral + arm_lat)
    across = unit(np.cross(up, lateral))  # forward up to sign
    leg_r = float(np.median(np.concatenate([lg.radius for lg in legs])))
    crotch = _crotch_height(mesh, legs, float(spine.points[0] @ up),
                            float(spine.at(SPINE_SHARES[0] * spine.arc[-1]) @ up), up)
    tops = _leg_piece_tops(mesh, legs, float(spine.at(SPINE_SHARES[1] * spine.arc[-1]) @ up), up)
    legs = [_raised_hip(lg, crotch, top, up) for lg, top in zip(legs, tops, strict=True)]
    placed = [_place_leg(lg, verts, heights, up, across, ground, height, leg_r) for lg in legs]
    front = GLTF_FRONT if mesh.source_format in ("glb", "gltf") and up @ GLTF_UP > 0.99 else None
    forward, evidence = _forward(placed, legs, head, verts, up, across, height, roles, curve,
                                 front)
    placed = [replace(lg, knee=lg.knee + KNEE_FORWARD * leg_r * forward) for lg in placed]
    left = unit(np.cross(up, forward))
    order_legs = sorted(range(2), key=lambda i: -float((legs[i].points[-1]) @ left))
    order_arms = sorted(range(2), key=lambda i: -float(arms[i].points[-1] @ left))
    evidence["left_axis"] = left
    return _assemble(mesh, spine, head, [legs[i] for i in order_legs],
                     [placed[i] for i in order_legs], [arms[i] for i in order_arms],
                     forward, up, height, ground, verts, evidence,
                     frozenset(int(n) for n in g.nodes if g.degree(n) >= 3))


# ----------------------------------------------------------------------------- curve paths


def curve_graph(curve: CurveSkeleton) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(len(curve.nodes)))
    for b, (a, z) in enumerate(curve.branch_nodes.tolist()):
        length = float(np.linalg.norm(np.diff(curve.branches[b], axis=0), axis=1).sum())
        if not g.has_edge(a, z) or g.edges[a, z]["length"] > length:
            g.add_edge(a, z, branch=b, length=length)
    return g


def limb_path(g: nx.Graph, curve: CurveSkeleton, a: int, z: int) -> LimbPath:
    """Dense polyline from node ``a`` to node ``z`` along the tree."""
    nodes = nx.shortest_path(g, a, z, weight="length")
    pts: list[F64] = [np.asarray(curve.nodes[a], np.float64)[None]]
    rad: list[F64] = []
    branches = []
    node_index = [0]
    for u, v in zip(nodes[:-1], nodes[1:], strict=True):
        b = int(g.edges[u, v]["branch"])
        p = np.asarray(curve.branches[b], np.float64)
        r = np.asarray(curve.branch_radius[b], np.float64)
        if int(curve.branch_nodes[b, 0]) != u:
            p, r = p[::-1], r[::-1]
        pts.append(p[1:])
        rad.append(r if not rad else r[1:])
        branches.append(b)
        node_index.append(node_index[-1] + len(p) - 1)
    points = np.vstack(pts)
    radius = np.concatenate(rad) if rad else np.zeros(1)
    if len(radius) != len(points):
        radius = np.interp(np.linspace(0, 1, len(points)), np.linspace(0, 1, len(radius)), radius)
    return LimbPath(points, radius, branches, nodes, node_index)


def _arms(g: nx.Graph, curve: CurveSkeleton, roles: dict[str, int], spine: LimbPath, head: LimbPath,
          legs: list[LimbPath], up: F64, height: float) -> list[LimbPath] | None:
    """The longest limb on each side hanging from the spine above the pelvis (the chest, or
    lower for arms held down, whose axis meets the torso's low) or the neck, to its node
    farthest from where it hangs (not the farthest along the axis: a strap fastened at the
    hand and lying back along the arm is longer that way)."""
    used = set(spine.nodes) | set(head.nodes) | {n for lg in legs for n in lg.nodes}
    lateral = horizontal(legs[0].points[-1] - legs[1].points[-1], up)
    cands: list[tuple[float, LimbPath]] = []
    bases = dict.fromkeys([roles["chest"], roles["neck"],
                           *(n for n in spine.nodes if n != roles["pelvis"])])
    for b in bases:
        for nb in g.neighbors(b):
            if nb in used:
                continue
            sub = g.subgraph(_side_component(g, b, nb)).copy()
            sub.add_edge(b, nb, **g.edges[b, nb])
            dist = nx.single_source_dijkstra_path_length(sub, b, weight="length")
            tip = max(dist, key=lambda n: (_reach(curve, b, n), -n))
            p = limb_path(g, curve, b, tip)
            if p.arc[-1] >= MIN_ARM * height:
                cands.append((float(p.arc[-1]), p))
    best: dict[bool, tuple[bool, float, LimbPath]] = {}
    mid = spine.points[-1]
    for length, p in cands:
        side = bool((p.points[-1] - mid) @ lateral > 0)
        key = (not _raised(p, up), length)  # an ear or a crest stands up; arms rest lower
        if side not in best or key > best[side][:2]:
            best[side] = (*key, p)
    if len(best) < 2:
        return None
    return [best[True][2], best[False][2]]


def _neck_above_arms(g: nx.Graph, curve: CurveSkeleton, roles: dict[str, int],
                     spine: LimbPath, head: LimbPath, legs: list[LimbPath], up: F64,
                     height: float) -> tuple[LimbPath, LimbPath, list[LimbPath] | None]:
    """Spine, head and arms with the neck moved up the head's path to the lowest fork
    from which two arms hang (neither raised: an ear or a crest stands up), for a figure
    whose axis put the neck below its shoulders (a robot's boxy chest seen as its neck);
    the paths unchanged and no arms when there is none."""
    for k in head.nodes[1:-1]:
        if g.degree(k) < 3:
            continue
        moved = {**roles, "neck": k}
        spine2 = limb_path(g, curve, roles["pelvis"], k)
        head2 = limb_path(g, curve, k, roles["head"])
        arms = _arms(g, curve, moved, spine2, head2, legs, up, height)
        if arms is not None and not any(_raised(a, up) for a in arms):
            return spine2, head2, arms
    return spine, head, None


def _raised(path: LimbPath, up: F64) -> bool:
    """Whether a limb's tip stands above its root by more than ``RAISED_RISE`` of its reach."""
    d = np.asarray(path.points[-1] - path.points[0], np.float64)
    return float(d @ up) > RAISED_RISE * float(np.linalg.norm(d))


def _reach(curve: CurveSkeleton, a: int, b: int) -> float:
    """Straight distance between two curve nodes."""
    return float(np.linalg.norm(np.asarray(curve.nodes[b]) - np.asarray(curve.nodes[a])))


def _side_component(g: nx.Graph, base: int, first: int) -> set[int]:
    """Nodes reachable from ``first`` without passing ``base``."""
    h = g.copy()
    h.remove_node(base)
    return set(nx.node_connected_component(h, first))


# ----------------------------------------------------------------------------- placement


@dataclass(frozen=True, slots=True)
class _Leg:
    thigh: F64
    knee: F64
    ankle: F64
    tip: F64  # the leg axis's lowest end
    foot_points: F64  # (m, 3) mesh vertices of the foot


def _place_leg(leg: LimbPath, verts: F64, heights: F64, up: F64, across: F64, ground: float,
               height: float, leg_r: float) -> _Leg:
    """Hip, knee and ankle of one leg, and the foot's vertices below the ankle (``heights``
    is ``verts @ up``)."""
    limb = leg.after_root()
    thigh = limb.points[0]
    tip = limb.points[-1]
    near = row_norms(horizontal(verts - tip, up)) <= LEG_REACH * leg_r + 1e-12
    foot_v = verts[near & (heights <= ground + SHIN_SLICES[1] * height)]
    ankle_h = _ankle_height(foot_v, up, across, ground, height)
    ankle = point_at_height(limb, ground + ankle_h, up)
    knee = middle(limb, 0.0, _arc_at(limb, ankle), KNEE_SHARE)
    ankle = _on_shin(limb, knee, ankle, up)
    below = foot_v[foot_v @ up <= ground + ankle_h + 1e-12] if len(foot_v) else foot_v
    return _Leg(thigh, knee, ankle, tip, below)


def _on_shin(limb: LimbPath, knee: F64, ankle: F64, up: F64) -> F64:
    """The ankle on the shin's line at the ankle's height: the axis at that height already
    turns into the foot. The line is fitted to the (despiked) axis over the middle of the
    shin (SHIN_FIT of the way from the ankle up to the knee); the ankle moves by at most the
    axis's radius there, and stays where it is when the shin holds fewer than 3 points."""
    lo, hi = float(ankle @ up), float(knee @ up)
    pts = despiked(limb).points
    h = pts @ up
    sel = (h >= lo + SHIN_FIT[0] * (hi - lo)) & (h <= lo + SHIN_FIT[1] * (hi - lo))
    if sel.sum() < 3 or float(np.ptp(h[sel])) <= 1e-12:
        return ankle
    coef = np.polyfit(h[sel], pts[sel], 1)  # (2, 3): each coordinate linear in the height
    on = coef[0] * lo + coef[1]
    shift = horizontal(on - ankle, up)
    reach = float(np.interp(_arc_at(limb, ankle), limb.arc, limb.radius))
    norm = float(np.linalg.norm(shift))
    if norm > reach:
        shift = shift * (reach / norm)
    return np.asarray(ankle + shift, np.float64)


def _crotch_height(mesh: Mesh, legs: list[LimbPath], pelvis_h: float, probe: float,
                   up: F64) -> float | None:
    """Height of the torso's underside between the legs, on the vertical line midway between
    the legs' roots: its highest surface crossing below the pelvis node (where the axis's
    legs part), or, higher, the bottom of its span inside the body that holds ``probe`` (a
    height inside the torso): where the legs part at a coat's hem, the body goes on inside
    the coat; or, higher, the first surface the line enters from outside above the pelvis
    node and below ``probe`` (the axis's legs may part below the trousers' underside); or,
    higher, the surface the line last enters below ``probe`` when it then
    stays inside past ``probe`` for UNDERSIDE_SPAN thigh radii (the torso over a loincloth,
    a strap or thighs that touch), from outside the body: a surface entered from inside
    another shell (a robot's overlapping parts) is no underside. None when nothing is there."""
    roots = [lg.after_root() for lg in legs]
    mid = 0.5 * (roots[0].points[0] + roots[1].points[0])
    hits, entering = _vertical_hits(np.asarray(mesh.vertices, np.float64), rigged_faces(mesh),
                                    mid, up)
    order = np.argsort(hits, kind="stable")
    hits, entering = hits[order], entering[order]
    below = hits[hits <= pelvis_h]
    found = [float(below.max())] if len(below) else []
    bottom = _span_bottom(hits, entering, probe)
    found += [] if bottom is None else [bottom]
    k = int(np.searchsorted(hits, probe))  # hits[k - 1] < probe <= hits[k]
    thick = UNDERSIDE_SPAN * float(np.median([_thigh_radius(r) for r in roots]))
    above = [float(h) for h, e in zip(hits, entering, strict=True)
             if pelvis_h < h < probe and e and _depth_below(hits, entering, float(h)) <= 0]
    found += above[:1]  # the underside the line first enters above where the legs part
    outside = 0 < k and _depth_below(hits, entering, float(hits[k - 1])) <= 0
    if 0 < k < len(hits) and entering[k - 1] and outside and hits[k] - hits[k - 1] >= thick:
        found.append(float(hits[k - 1]))  # the torso's own underside, over a loincloth
    return max(found, default=None)


def _depth_below(hits: F64, entering: BoolA, height: float) -> int:
    """How many shells a vertical line is inside just below ``height``, from its sorted
    crossings (one per shared edge that the line goes through)."""
    tol = 1e-9 * max(1.0, float(np.abs(hits).max(initial=0.0)))
    sel = hits < height - tol
    h, e = hits[sel], entering[sel]
    again = np.concatenate([np.zeros(min(len(h), 1), bool),
                            (np.diff(h) <= tol) & (e[1:] == e[:-1])])
    return int(np.sum(np.where(e[~again], 1, -1)))


def _span_bottom(hits: F64, entering: BoolA, probe: float) -> float | None:
    """Bottom of the span inside the body that holds height ``probe``, from a vertical
    line's sorted crossings; None when there is none or the crossings do not nest (open or
    flipped shells)."""
    tol = 1e-9 * max(1.0, float(np.abs(hits).max(initial=0.0)))
    again = np.concatenate([[False], (np.diff(hits) <= tol) & (entering[1:] == entering[:-1])])
    hits, entering = hits[~again], entering[~again]  # a line through a shared edge
    depth = np.cumsum(np.where(entering, 1, -1))
    if len(hits) == 0 or depth.min() < 0 or depth[-1] != 0:
        return None
    spans = inside_spans(hits, entering).reshape(-1, 2)
    holding = spans[(spans[:, 0] <= probe) & (spans[:, 1] >= probe)]
    return float(holding[0, 0]) if len(holding) else None


def _leg_piece_tops(mesh: Mesh, legs: list[LimbPath], below: float, up: F64
                    ) -> list[F64 | None]:
    """Per leg, the top of the mesh piece (connected body) its foot belongs to, when that
    piece is the leg itself: it holds no other foot and rises above the axis's leg root, as a
    leg modelled apart and hidden under a skirt or a coat does, but stays below ``below``
    (the chest joint's height; higher, the piece is the body). The top is the centre of the
    piece's vertices within LEG_PROBE[0] of the piece's length of its highest point, at that
    point's height; else None."""
    verts = np.asarray(mesh.vertices, np.float64)
    label = np.asarray(mesh.component, np.int64)
    rigged = np.flatnonzero(np.asarray(mesh.rig_mask, bool))
    if len(rigged) == 0:
        return [None] * len(legs)
    heights = verts @ up
    feet = [int(rigged[np.argmin(row_norms(verts[rigged] - lg.points[-1]))]) for lg in legs]
    out: list[F64 | None] = []
    for k, lg in enumerate(legs):
        mine = label == label[feet[k]]
        top, low = float(heights[mine].max()), float(heights[mine].min())
        alone = all(label[f] != label[feet[k]] for j, f in enumerate(feet) if j != k)
        root = float(lg.after_root().points[0] @ up)
        if not (alone and root < top < below):
            out.append(None)
            continue
        cap = verts[mine & (heights >= top - LEG_PROBE[0] * (top - low))].mean(axis=0)
        out.append(cap + (top - float(cap @ up)) * up)
    return out


def _vertical_hits(verts: F64, faces: np.ndarray, through: F64, up: F64) -> tuple[F64, BoolA]:
    """Heights where the vertical line through ``through`` crosses the faces, and whether
    each crossing, going up, enters its face's front (the face looks down)."""
    if len(faces) == 0:
        return np.zeros(0), np.zeros(0, bool)
    e1 = unit(np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(up, e1)
    flat = (verts - through) @ np.stack([e1, e2]).T  # (n, 2) horizontal offsets
    faces = faces[_straddling(flat, faces)]  # the others' projections miss the origin
    a, b, c = flat[faces[:, 0]], flat[faces[:, 1]], flat[faces[:, 2]]
    # barycentric coordinates of the origin in each face's horizontal projection
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-30
    safe = np.where(ok, det, 1.0)
    u = (-a[:, 0] * (c[:, 1] - a[:, 1]) + a[:, 1] * (c[:, 0] - a[:, 0])) / safe
    v = (-a[:, 1] * (b[:, 0] - a[:, 0]) + a[:, 0] * (b[:, 1] - a[:, 1])) / safe
    inside = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
    h = verts @ up
    f = faces[inside]
    normal = np.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    return (np.asarray((1.0 - u[inside] - v[inside]) * h[f[:, 0]] + u[inside] * h[f[:, 1]]
                       + v[inside] * h[f[:, 2]], np.float64), normal @ up < 0.0)


def _straddling(flat: F64, faces: np.ndarray) -> BoolA:
    """(m,) faces whose corners' horizontal offsets (n, 2) do not all lie strictly on one
    side of the origin along either axis (the only ones whose projection can hold it)."""
    out = np.ones(len(faces), bool)
    for k in range(2):
        for side in (flat[:, k] > 0.0, flat[:, k] < 0.0):
            out &= ~(side[faces[:, 0]] & side[faces[:, 1]] & side[faces[:, 2]])
    return out


def _thigh_radius(limb: LimbPath) -> float:
    """The leg's axis radius over its upper part (LEG_PROBE)."""
    arc = limb.arc
    sel = (arc >= LEG_PROBE[0] * arc[-1]) & (arc <= LEG_PROBE[1] * arc[-1])
    return float(np.median(limb.radius[sel] if sel.any() else limb.radius))


def _raised_hip(leg: LimbPath, crotch: float | None, piece_top: F64 | None, up: F64
                ) -> LimbPath:
    """The hip joint sits inside the pelvis on the thigh's line (:func:`_thigh_line`), where
    the axis (whose legs part at the crotch, or at a skirt's hem, or at a junction off the
    thigh) may have no node: HIP_ABOVE_CROTCH thigh radii below the top of a leg modelled as
    a piece of its own, else as far above the crotch (at most HIP_RISE_MAX thigh radii above
    the axis's leg root); a leg root already higher keeps its height. ``leg`` runs pelvis ->
    foot."""
    limb = leg.after_root()
    r_top = _thigh_radius(limb)
    root_h = float(limb.points[0] @ up)
    length = float(limb.arc[-1])
    line = _thigh_line(limb)
    if line is None or length <= 0.0:
        return leg
    p0, d = line
    climb = float(d @ up)
    if climb <= 0.3:
        return leg
    if piece_top is not None and float(piece_top @ up) - HIP_ABOVE_CROTCH * r_top > root_h:
        top_h = float(piece_top @ up) - HIP_ABOVE_CROTCH * r_top
    elif crotch is not None:
        top_h = root_h + max(0.0, min(crotch + HIP_ABOVE_CROTCH * r_top - root_h,
                                      HIP_RISE_MAX * r_top))
    else:
        top_h = root_h
    top = p0 + (top_h - float(p0 @ up)) / climb * d
    rest = limb.arc > LEG_PROBE[0] * length
    return LimbPath(np.vstack([leg.points[:1], top, limb.points[rest]]),
                    np.concatenate([leg.radius[:1], limb.radius[:1], limb.radius[rest]]),
                    leg.branches, leg.nodes, [0, 1])


def _thigh_line(limb: LimbPath) -> tuple[F64, F64] | None:
    """A point and the upward unit direction of the thigh: the least-squares line through
    the axis points past the root within THIGH_FIT of the leg's length (the root node may be
    a junction off the thigh); None with fewer than two such points."""
    arc = limb.arc
    sel = (arc >= THIGH_FIT[0] * arc[-1]) & (arc <= THIGH_FIT[1] * arc[-1])
    sel[0] = False
    if sel.sum() < 2:
        return None
    pts = limb.points[sel]
    centre = pts.mean(axis=0)
    d = np.linalg.svd(pts - centre, full_matrices=False)[2][0]
    if float(d @ (limb.points[0] - limb.points[-1])) < 0:
        d = -d
    return np.asarray(centre, np.float64), unit(d)


def _ankle_height(foot_v: F64, up: F64, across: F64, ground: float, height: float) -> float:
    """Height above the ground where the foot widens out of the shin: the top of the highest
    horizontal slice (in ANKLE_RANGE) that is FOOT_WIDEN x longer front to back than the
    shin; ANKLE_DEFAULT if none is, or if the whole range is that wide (a boot)."""
    if len(foot_v) < 8:
        return ANKLE_DEFAULT * height
    h = (foot_v @ up - ground) / max(height, 1e-12)
    f = foot_v @ across
    edges = np.linspace(0.0, SHIN_SLICES[1], SLICES + 1)
    length = np.full(SLICES, np.nan)
    for k in range(SLICES):
        sel = (h >= edges[k]) & (h < edges[k + 1])
        if sel.sum() >= 2:
            length[k] = float(np.ptp(f[sel]))
    mids = 0.5 * (edges[:-1] + edges[1:])
    shin = length[(mids >= SHIN_SLICES[0]) & np.isfinite(length)]
    if len(shin) == 0:
        return ANKLE_DEFAULT * height
    ref = float(np.median(shin))
    wide = np.flatnonzero(np.isfinite(length) & (length > FOOT_WIDEN * ref)
                          & (mids <= ANKLE_RANGE[1]))
    if len(wide) == 0 or edges[wide[-1] + 1] >= ANKLE_RANGE[1]:
        return ANKLE_DEFAULT * height  # no widening, or a boot as wide as the whole zone
    return float(np.clip(edges[wide[-1] + 1], ANKLE_RANGE[0], ANKLE_RANGE[1])) * height


def point_at_height(path: LimbPath, target: float, up: F64) -> F64:
    """The last point of ``path`` (root -> tip) at or above height ``target``."""
    h = path.points @ up
    above = np.flatnonzero(h >= target)
    if len(above) == 0:
        return np.asarray(path.points[0], np.float64)
    i = int(above[-1])
    if i + 1 >= len(path.points):
        return np.asarray(path.points[i], np.float64)
    a, b = path.points[i], path.points[i + 1]
    t = (h[i] - target) / max(h[i] - h[i + 1], 1e-12)
    return np.asarray(a + np.clip(t, 0.0, 1.0) * (b - a), np.float64)


def _arc_at(path: LimbPath, p: F64) -> float:
    """Arc length of the path point nearest ``p``."""
    return float(path.arc[int(np.argmin(np.linalg.norm(path.points - p, axis=1)))])


def middle(path: LimbPath, s0: float, s1: float, share: float) -> F64:
    """The middle joint between arc lengths s0 and s1. A limb is bent when some point of
    BEND_WINDOW turns more than BEND_MIN_DEG and the limb turns there as a whole
    (BEND_CHORD_SHARE); its joint is then the bend's apex, the window's point farthest from
    the chord s0 -> s1 (one smooth hump, so the pick does not hop between the local turn
    maxima of a gently curved limb as its tessellation changes). A straight limb's joint is
    the point at ``share`` of the way. Turns and that share are measured on the path
    with single-point spikes removed (a three-point median), so one stray axis point is no
    bend and does not lengthen the way either."""
    arc = path.arc
    span = s1 - s0
    if span <= 0:
        return path.at(s0)
    flat = despiked(path)
    smooth = flat.points

    def at(s: float) -> F64:  # the despiked path, by the path's own arc length
        return np.array([np.interp(s, arc, smooth[:, k]) for k in range(3)])

    win = np.flatnonzero((arc >= s0 + BEND_WINDOW[0] * span) & (arc <= s0 + BEND_WINDOW[1] * span))
    start, end, whole = at(s0), at(s1), np.deg2rad(BEND_CHORD_SHARE * BEND_MIN_DEG)
    bent = any(
        _turn(at(arc[i] - BEND_SPAN * span), smooth[i], at(arc[i] + BEND_SPAN * span))
        > np.deg2rad(BEND_MIN_DEG) and _turn(start, smooth[i], end) > whole for i in win)
    if bent:  # the apex: the window's point farthest from the chord
        return np.asarray(smooth[win[int(np.argmax(_chord_distance(smooth[win], start, end)))]],
                          np.float64)
    index = np.arange(len(arc), dtype=np.float64)
    t0, t1 = (float(np.interp(np.interp(s, arc, index), index, flat.arc)) for s in (s0, s1))
    return flat.at(t0 + share * (t1 - t0))


def _chord_distance(points: F64, a: F64, b: F64) -> F64:
    """(k,) distance of each point from the line through a and b (from a when they meet)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    rel = points - a
    if length < 1e-12:
        return np.asarray(np.linalg.norm(rel, axis=1), np.float64)
    axis = axis / length
    return np.asarray(np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1), np.float64)


def _turn(a: F64, b: F64, c: F64) -> float:
    """Angle (radians) between a -> b and b -> c; 0 when either is degenerate."""
    u, v = b - a, c - b
    nu, nv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if nu < 1e-12 or nv < 1e-12:
        return 0.0
    return float(np.arccos(np.clip(u @ v / (nu * nv), -1.0, 1.0)))


def despiked(path: LimbPath) -> LimbPath:
    """``path`` with each interior point replaced by the per-axis median of it and its two
    neighbours (the ends stay)."""
    pts = path.points
    if len(pts) < 3:
        return path
    out = pts.copy()
    out[1:-1] = np.median(np.stack([pts[:-2], pts[1:-1], pts[2:]]), axis=0)
    return LimbPath(out, path.radius, path.branches, path.nodes, path.node_index)


def _place_arm(arm: LimbPath, chest: F64, neck: F64, half_width: float, up: F64,
              junctions: frozenset[int] = frozenset()) -> dict[str, F64]:
    """Shoulder, upper arm, elbow, wrist and hand tip of one arm (``arm`` runs chest -> tip):
    the upper arm where the arm's axis leaves the torso's half width, else at its root, and
    for an arm held down, up along its line at shoulder height (:func:`_raised_root`). When
    the hand's fingers are apart in the mesh (the axis forks past the wrist, at a node in
    ``junctions``, past the elbow), the longest finger, which the arm's axis runs out along,
    gets the middle finger's chain: proximal where it leaves the palm (the fork, or ``PALM``
    of the way from the wrist to the tip when the fork is the thumb's at the wrist), then
    intermediate and distal at the phalanges' shares of its length (:data:`PHALANGES`)."""
    coarse = _leaving(arm, chest, half_width, up, exact=False) or arm.after_root()
    limb = _raised_root(coarse, chest, neck, half_width, up)
    if limb is coarse:  # not held down: the exact crossing
        limb = _leaving(arm, chest, half_width, up) or coarse
    upper = limb.points[0]
    arc = limb.arc
    length = float(arc[-1])
    win = np.flatnonzero((arc >= WRIST_WINDOW[0] * length) & (arc <= WRIST_WINDOW[1] * length))
    s_wrist = WRIST_SHARE * length
    if len(win) >= 3:
        r = limb.radius[win]
        k = int(np.argmin(r))
        if r[k] <= WRIST_NARROW * float(np.median(r)):
            s_wrist = float(arc[win[k]])
    wrist = limb.at(s_wrist)
    elbow = middle(limb, 0.0, s_wrist, ELBOW_SHARE)
    # the clavicle runs level from the spine out to the upper arm (Mixamo's and Ready
    # Player Me's Shoulder joints stand at their upper arm's height)
    shoulder = chest + SHOULDER_SHARE * horizontal(upper - chest, up) + float((upper - chest) @ up) * up
    out = {"Shoulder": shoulder, "UpperArm": upper, "LowerArm": elbow, "Hand": wrist,
           "HandEnd": limb.points[-1]}
    w = int(np.argmin(np.linalg.norm(arm.points - wrist, axis=1)))
    e = int(np.argmin(np.linalg.norm(arm.points - elbow, axis=1)))
    half = 0.5 * (float(arm.arc[e]) + float(arm.arc[w]))  # past the forearm's middle: a
    forks = [k for n, k in zip(arm.nodes, arm.node_index, strict=True)  # fork nearer the
             if n in junctions and e < k < len(arm.points) - 2  # elbow is a spike, no hand
             and float(arm.arc[k]) > half]
    if forks:
        root = forks[0]
        if root <= w:  # the thumb parts at the wrist: the finger starts past the palm
            s_root = float(arm.arc[w]) + PALM * float(arm.arc[-1] - arm.arc[w])
            root = min(int(np.searchsorted(arm.arc, s_root)), len(arm.points) - 2)
        finger = LimbPath(arm.points[root:], arm.radius[root:], arm.branches, arm.nodes, [0])
        f_len = float(finger.arc[-1])
        out.update(MiddleProximal=finger.points[0], MiddleIntermediate=finger.at(PHALANGES[0] * f_len),
                   MiddleDistal=finger.at(PHALANGES[1] * f_len))
    return out


def _leaving(path: LimbPath, centre: F64, reach: float, up: F64, *, exact: bool = True
             ) -> LimbPath | None:
    """The part of ``path`` from where it first gets ``reach`` away from ``centre``
    horizontally: the exact crossing on the segment, so the start does not jump by a point's
    spacing with the tessellation (``exact=False``: from the first point outside, which the
    held-down arm's probe shares, ARM_PROBE, were measured on); None when it never does or
    only within its last two points."""
    off = horizontal(path.points - centre, up)
    out = row_norms(off) >= reach
    first = int(np.argmax(out)) if out.any() else -1
    if not 0 <= first < len(path.points) - 2:
        return None
    start, r0 = path.points[first], float(path.radius[first])
    if exact and first > 0:
        a, d = off[first - 1], off[first] - off[first - 1]
        # |a + t d| = reach, the root in (0, 1]: a is inside, a + d outside
        qa, qb, qc = float(d @ d), float(a @ d), float(a @ a) - reach * reach
        t = (-qb + np.sqrt(max(qb * qb - qa * qc, 0.0))) / qa if qa > 0 else 1.0
        t = float(np.clip(t, 0.0, 1.0))
        start = path.points[first - 1] + t * (path.points[first] - path.points[first - 1])
        r0 = float(path.radius[first - 1] + t * (path.radius[first] - path.radius[first - 1]))
    keep = slice(first + 1, None) if np.allclose(start, path.points[first]) else slice(first, None)
    return LimbPath(np.vstack([start, path.points[keep]]),
                    np.concatenate([[r0], path.radius[keep]]), path.branches, path.nodes, [0])


def _raised_root(limb: LimbPath, chest: F64, neck: F64, half_width: float, up: F64) -> LimbPath:
    """An arm held down meets the torso's outline at the armpit, below the shoulder: its
    axis is prolonged back up along the upper arm's line, as seen from the front (the line
    keeps its depth), to shoulder height (``SHOULDER_RISE`` of the way from the chest to the
    neck), no nearer the spine sideways than ``SHOULDER_INSET`` half widths (a line that
    gets there lower goes on straight up). An arm held out level, or raised, is left as it
    is."""
    length = float(limb.arc[-1])
    p0, d = limb.at(ARM_PROBE[0] * length), limb.at(ARM_PROBE[1] * length)
    side = horizontal(limb.points[-1] - chest, up)
    if float(np.linalg.norm(side)) <= 0.0:
        return limb
    side = unit(side)
    ahead = np.cross(up, side)  # the line keeps its depth: no drift behind or before the body
    d = d - p0
    d = d - float(d @ ahead) * ahead
    norm = float(np.linalg.norm(d))
    if norm <= 0.0:
        return limb
    d = d / norm
    drop = -float(d @ up)
    target = float((chest + SHOULDER_RISE * (neck - chest)) @ up)
    rise = target - float(p0 @ up)
    if drop < HANGING_MIN or float(limb.points[0] @ up) >= target:
        return limb
    t = np.linspace(0.0, rise / drop, 33)
    q = p0[None] - t[:, None] * d[None]
    ok = (q - chest) @ side >= SHOULDER_INSET * half_width
    k = int(np.argmin(ok)) - 1 if not ok.all() else len(t) - 1
    if k < 0:
        return limb
    top = q[k] + (target - float(q[k] @ up)) * up  # short of the inset: straight on up
    rest = limb.arc > ARM_PROBE[0] * length  # the line replaces the bend into the armpit
    return LimbPath(np.vstack([top, p0, limb.points[rest]]),
                    np.concatenate([limb.radius[:1], limb.radius[:1], limb.radius[rest]]),
                    limb.branches, limb.nodes, [0])


# ----------------------------------------------------------------------------- facing


def _forward(legs: list[_Leg], leg_paths: list[LimbPath], head: LimbPath, verts: F64, up: F64,
             across: F64, height: float, roles: dict[str, int],
             curve: CurveSkeleton, front: F64 | None = None) -> tuple[F64, dict[str, Any]]:
    """The character's forward (``+across`` or ``-across``) and the evidence: toes reach
    ahead of the ankles, knees bend forward, the face stands out ahead of the neck, and
    the file format's own front (``front``: glTF's +Z), which decides when those are weak
    (a stylised figure's straight legs, boots and a head whose hair or hood reaches back)."""
    toes = 0.0
    for lg in legs:
        if len(lg.foot_points):
            f = (lg.foot_points - lg.ankle) @ across
            toes += float(f.max() + f.min())
    knees = 0.0
    for lg in legs:
        line = lg.ankle - lg.thigh
        t = float(np.clip(float((lg.knee - lg.thigh) @ line) / max(float(line @ line), 1e-24), 0.0, 1.0))
        knees += float((lg.knee - (lg.thigh + t * line)) @ across)
    neck = head.points[0]
    top = head.points[-1]
    hv = verts[(verts @ up >= neck @ up) & (verts @ up <= top @ up)]
    face = 0.0
    if len(hv):
        f = (hv - neck) @ across
        face = float(f.max() + f.min())
    cues = {"toes": toes / (2 * height), "knees": knees / (2 * height), "face": face / height}
    weights = {"toes": 1.0, "knees": 0.5, "face": FACE_WEIGHT, "format": 1.0}
    if front is not None:
        cues["format"] = FORMAT_FRONT * float(front @ across)
    score = sum(weights[k] * v for k, v in cues.items())
    total = sum(weights[k] * abs(v) for k, v in cues.items())
    sign = 1.0 if score >= 0 else -1.0
    agree = sum(1 for v in cues.values() if v * sign > 0)
    confidence = 0.0 if total <= 0 else abs(score) / total
    forward = sign * across
    return forward, {"cues": cues, "agreeing_cues": agree, "confidence": confidence}


# ----------------------------------------------------------------------------- assembly


def _torso(points: F64, thighs: float, up: F64) -> dict[str, F64]:
    """Hips, spine, chest and the clavicles' base on the spine's axis ``points`` (n, 3, from
    its bottom up to the neck, its last point), at their shares of the way up from the
    thighs' height to the neck, and the neck. The pelvis joint sits between the legs'
    roots, never below them, under the spine's first point at that height (its points below
    may lie between legs under a coat)."""
    h = points @ up
    torso = max(float(h[-1]) - thighs, 0.0)
    level = max(thighs + HIPS_RISE * torso, float(h[0]))
    above = np.flatnonzero(h >= level - 1e-12)
    k = int(above[0]) if len(above) else len(points) - 1
    pos = {"hips": points[k] + (level - float(h[k])) * up}
    for bone, share in (("spine", SPINE_RISE), ("chest", CHEST_RISE), ("clavicle", CLAVICLE_RISE)):
        pos[bone] = _point_at_height(points[k:], thighs + share * torso, up)
    pos["neck"] = np.asarray(points[-1], np.float64)
    return pos


def _point_at_height(points: F64, height: float, up: F64) -> F64:
    """Where the polyline ``points`` (n, 3) first reaches ``height``, interpolated between
    two points; its first point when it starts there, its last when it never does."""
    h = points @ up
    above = np.flatnonzero(h >= height)
    if len(above) == 0:
        return np.asarray(points[-1], np.float64)
    i = int(above[0])
    if i == 0:
        return np.asarray(points[0], np.float64)
    t = (height - float(h[i - 1])) / max(float(h[i] - h[i - 1]), 1e-12)
    return np.asarray(points[i - 1] + t * (points[i] - points[i - 1]), np.float64)


def _neck_top(path: LimbPath, below: float, up: F64) -> float:
    """The height where the neck widens into the head: the first point above the path's
    narrowest (under ``below``, and below its widest there) that is NECK_WIDEN times as
    wide; where none is, the path's top when the path ends below ``below`` (a narrow neck
    whose axis stops under the head), else -inf (a head that never widens out of its neck,
    a big round one seen whole: the head then starts at the neck)."""
    h = path.points @ up
    low = np.flatnonzero(h <= below)
    if len(low) == 0:
        return -np.inf
    low = low[:int(np.argmax(path.radius[low])) + 1]  # the neck comes before the head's widest
    k = int(low[np.argmin(path.radius[low])])
    wide = np.flatnonzero((path.radius[k:] > NECK_WIDEN * path.radius[k]) & (h[k:] <= below))
    if len(wide):
        return float(h[k + wide[0]])
    return float(h.max()) if float(h.max()) < below else -np.inf


def _lowered_neck(pos: dict[str, F64], arms: list[LimbPath], up: F64) -> float | None:
    """The height of the neck joint (the base of the neck) when it lies below the spine's
    top: the top of the shoulders (the upper arms' height plus their radius), where the
    spine's axis runs on above them into the head, but never below the shoulder joints or
    the chest; None when the spine's top is already there."""
    arm_r = float(np.mean([_thigh_radius(a.after_root()) for a in arms]))
    top = float(np.mean([pos[f"{s}UpperArm"] @ up for s in ("left", "right")])) + arm_r
    floor = float(np.mean([pos[f"{s}Shoulder"] @ up for s in ("left", "right")]))
    return top if floor < top < float(pos["neck"] @ up) else None


def _first_at_height(path: LimbPath, height: float, up: F64) -> int:
    """Index of the first point of ``path`` at or above ``height`` (its last when none);
    0 when it starts there."""
    above = np.flatnonzero(path.points @ up >= height - 1e-12)
    return int(above[0]) if len(above) else len(path.points) - 1


def _assemble(mesh: Mesh, spine: LimbPath, head: LimbPath, legs: list[LimbPath],
              placed: list[_Leg], arms: list[LimbPath], forward: F64, up: F64, height: float,
              ground: float, verts: F64, evidence: dict[str, Any],
              junctions: frozenset[int] = frozenset()) -> Template:
    """Template joints in parent-first order, with the branches each limb claims."""
    thighs = float(np.mean([lg.thigh @ up for lg in placed]))
    pos = _torso(spine.points, thighs, up)
    clavicle = pos.pop("clavicle")
    rise = float((head.points[-1] - pos["neck"]) @ up)  # the head stands on the neck: a
    pos["head"] = pos["neck"] + HEAD_SHARE * rise * up  # boxy head's leaf may be a corner
    pos["headEnd"] = pos["neck"] + rise * up
    length = float(spine.arc[-1])
    half_width = float(np.max(spine.radius[(spine.arc >= TORSO_WIDTH[0] * length)
                                              & (spine.arc <= TORSO_WIDTH[1] * length)]))
    for side, arm in zip(("left", "right"), arms, strict=True):
        for bone, p in _place_arm(arm, clavicle, pos["neck"], half_width, up,
                                  junctions).items():
            pos[side + bone] = p
        if side + "MiddleProximal" not in pos:  # the silhouette showed no finger apart
            pos.update(_mesh_fingers(mesh, pos, side, forward))
    neck_h = _lowered_neck(pos, arms, up)
    if neck_h is not None:  # the torso's joints keep their shares of the way up to the neck
        i = int(np.flatnonzero(spine.points @ up >= neck_h)[0])
        neck = _point_at_height(spine.points, neck_h, up)
        pos.update({b: p for b, p in _torso(np.vstack([spine.points[:i], neck]), thighs,
                                            up).items() if b != "clavicle"})
        # the head joint (the skull's base) where the spine's axis meets the head, or
        # above it (a boxy head's leaf may be a corner) at HEAD_SHARE of the way up from the
        # neck to the head's top when that is higher
        # ... unless the spine's axis runs on past the head's middle (a big round head
        # whose leaf is a tuft or a notch between ears): then on that axis at HEAD_SHARE
        top = spine.points[-1]
        rise = float((head.points[-1] - neck) @ up)
        lift = neck_h + HEAD_SHARE * rise - float(top @ up)
        if float((top - neck) @ up) > HEAD_THROUGH * rise:
            above = LimbPath(spine.points[i - 1:], spine.radius[i - 1:], [], [], [])
            skull = max(neck_h + HEAD_SHARE * rise,
                        _neck_top(above, neck_h + NECK_SEARCH * rise, up))
            pos["head"] = _point_at_height(above.points, skull, up)
        else:
            pos["head"] = top + max(lift, 0.0) * up
    leg_r = float(np.median(np.concatenate([lg.radius for lg in legs])))
    for side, lg in zip(("left", "right"), placed, strict=True):
        pos[side + "UpperLeg"] = lg.thigh
        pos[side + "LowerLeg"] = lg.knee
        pos[side + "Foot"] = lg.ankle
        toe, end = _toes(lg, forward, up, ground, leg_r)
        if toe is not None:
            pos[side + "Toes"] = toe
            pos[side + "ToesEnd"] = end
        else:
            pos[side + "FootEnd"] = end
    bones = [b for b in STANDARD if b in pos]
    index = {b: i for i, b in enumerate(bones)}
    parents = np.array([-1 if b == "hips" else index[_parent(b, pos)] for b in bones], np.int64)
    chains = {
        "spine": ["hips", "spine", "chest", "neck"], "head": ["neck", "head", "headEnd"],
        **{f"{s}_arm": _arm_chain(s, pos) for s in ("left", "right")},
        **{f"{s}_leg": ["hips", f"{s}UpperLeg", f"{s}LowerLeg", f"{s}Foot",
                        *((f"{s}Toes", f"{s}ToesEnd") if f"{s}Toes" in pos else
                          (f"{s}FootEnd",))] for s in ("left", "right")},
    }
    branch_chain: dict[int, str] = {}
    claimed: set[int] = set()
    for name, path in (("spine", spine), ("head", head), ("left_arm", arms[0]),
                       ("right_arm", arms[1]), ("left_leg", legs[0]), ("right_leg", legs[1])):
        for b in path.branches:
            branch_chain.setdefault(b, name)
        claimed |= set(path.nodes)
    return Template(
        bones=tuple(bones), positions=np.array([pos[b] for b in bones], np.float64),
        parents=parents, chains={k: [index[b] for b in v] for k, v in chains.items()},
        branch_chain=branch_chain, claimed_nodes=frozenset(claimed),
        forward=np.asarray(forward, np.float64), evidence=evidence,
        standard=tuple(STANDARD[b][0] for b in bones), ends=END_BONES,
    )


def _mesh_fingers(mesh: Mesh, pos: dict[str, F64], side: str, forward: F64) -> dict[str, F64]:
    """The joints of the fingers that the mesh parts at ``side``'s hand
    (:func:`autoragdoll.pipeline.fingers.find`, on every face: a robot's finger segments are
    shells too small to be rigged by size), replacing the hand's tip; {} when none."""
    found = fingers.find(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                         pos[side + "Hand"], pos[side + "LowerArm"], pos[side + "HandEnd"],
                         forward, PHALANGES)
    if not found:
        return {}
    del pos[side + "HandEnd"]
    pos[side + "Hand"] = _wrist_behind_palm(pos[side + "Hand"], pos[side + "LowerArm"], found)
    return {f"{side}{f.kind}{part}": p for f in found
            for part, p in zip((*DIGITS[f.kind], "End"), f.joints, strict=True)}


def _wrist_behind_palm(wrist: F64, elbow: F64, found: tuple[fingers.Finger, ...]) -> F64:
    """The wrist moved back along the forearm, where it lies nearer the knuckles (the
    fingers' first joints) than ``PALM_FINGERS`` times the longest finger: a palm is longer than a
    finger (wrist to knuckles about 1.4 middle fingers), and a wrist placed by the arm's
    narrowing can sit at the knuckles. Never behind the forearm's middle."""
    digits = [f for f in found if f.kind != "Thumb"] or list(found)
    knuckles = np.mean([f.joints[0] for f in digits], axis=0)
    longest = max(float(np.linalg.norm(f.joints[-1] - f.joints[0])) for f in digits)
    fore = wrist - elbow
    span = float(np.linalg.norm(fore))
    if span <= 0.0:
        return wrist
    d = fore / span
    short = PALM_FINGERS * longest - float((knuckles - wrist) @ d)
    return wrist - min(max(short, 0.0), 0.5 * span) * d


def _arm_chain(side: str, pos: dict[str, F64]) -> list[str]:
    """An arm's chain: chest to hand, then each finger from the hand (the hand repeats
    before each, so that consecutive joints are bones), or the hand's tip."""
    arm = ["chest", f"{side}Shoulder", f"{side}UpperArm", f"{side}LowerArm", f"{side}Hand"]
    if f"{side}HandEnd" in pos:
        return [*arm, *(f"{side}{f}" for f in FINGER if f"{side}{f}" in pos), f"{side}HandEnd"]
    out = arm[:]
    for f, parts in DIGITS.items():
        bones = [f"{side}{f}{part}" for part in (*parts, "End")]
        if bones[0] in pos:
            out += ([] if out[-1] == f"{side}Hand" else [f"{side}Hand"]) + bones
    return out


def _parent(bone: str, pos: dict[str, F64]) -> str:
    if bone.endswith("HandEnd") and bone.replace("HandEnd", "MiddleDistal") in pos:
        return bone.replace("HandEnd", "MiddleDistal")
    parent = STANDARD[bone][1]
    if parent is not None:
        return parent
    return "chest" if bone.endswith("Shoulder") else "hips"


def _toes(leg: _Leg, forward: F64, up: F64, ground: float, leg_r: float) -> tuple[F64 | None, F64]:
    """The toe joint (ball of the foot) and the toe tip, or (None, foot tip) for a foot that
    does not reach ahead of the ankle."""
    pts = leg.foot_points
    if len(pts) == 0:
        return None, leg.tip
    f = (pts - leg.ankle) @ forward
    tip = pts[int(np.argmax(f))]
    reach = float(f.max())
    if reach < TOES_MIN * leg_r:
        return None, leg.tip
    ankle_h = float(leg.ankle @ up) - ground
    level = ground + TOE_LEVEL * ankle_h
    ahead = leg.ankle + horizontal(tip - leg.ankle, up)
    ball = leg.ankle + BALL_SHARE * (ahead - leg.ankle)
    ball = ball + (level - float(ball @ up)) * up
    end = ahead + (level - float(ahead @ up)) * up
    return ball, end


def horizontal(v: F64, up: F64) -> F64:
    v = np.asarray(v, np.float64)
    if v.ndim == 1:
        return np.asarray(v - (v @ up) * up, np.float64)
    return np.asarray(v - (v @ up)[:, None] * up[None], np.float64)


def unit(v: F64) -> F64:
    n = float(np.linalg.norm(v))
    return np.asarray(v / n if n > 1e-12 else np.array([1.0, 0.0, 0.0]), np.float64)
