"""Quadruped template: spine, neck, head, tail and four legs placed on the lifted axis.

The four legs are the leaf branches that reach the ground in four separate places. They pair
up by where they join the body: the pair nearer the head are the front legs. The body runs
between the two pairs' roots (pelvis at the hind pair, chest at the front pair; these, the
tail's root and the legs' roots are raised to the body's middle, a body radius under the
back, from the low junctions where the legs meet the axis), the head is
the highest other leaf (at the front end), the tail the thinnest one at the hind end; when
that tail is much the thicker of the two (a pig's curled tail stands higher than its head),
the two ends swap. Forward
points from the pelvis to the chest; the animal's left is ``up x forward``.

Roles (the "standard" joint names, and the keys of skeleton.json's ``quadruped`` map):
``pelvis``, ``spine_1``, ``spine``, ``spine_3`` (a quarter, half and three quarters of the
way to the chest), ``chest``, ``neck``, ``neck_2`` (halfway from the neck to the head),
``head``, ``tail`` (the tail's root), ``tail_1``, ``tail_mid`` and ``tail_3`` (a quarter,
half and three quarters of the way to its tip), and for each leg in ``front_left``,
``front_right``, ``hind_left``, ``hind_right``: ``<leg>_upper`` (hip or shoulder),
``<leg>_lower`` (elbow or stifle, where the leg leaves the body's underside), ``<leg>_hock``
(carpus or hock), ``<leg>_foot`` (fetlock, ankle or wrist) and ``<leg>_toe``
(where the hoof or paw meets the ground: the leg's tip, kept as a joint, as quadruped rigs
keep it for foot contact and IK). Tips, not in the map (written only with the
end_joints option): ``head_end`` and ``tail_end``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import networkx as nx
import numpy as np

from autoragdoll.pipeline.biped_template import (
    LimbPath,
    Template,
    curve_graph,
    horizontal,
    limb_path,
    middle,
    point_at_height,
    unit,
)
from autoragdoll.pipeline.classification import CONTACT_APART, GROUND_ZONE
from autoragdoll.pipeline.geometry import row_norms
from autoragdoll.pipeline.results import F64, CurveSkeleton, Mesh

NECK_SHARE, HEAD_SHARE = 0.3, 0.65  # along the chest -> head tip path
NECK_2_SHARE = 0.5 * (NECK_SHARE + HEAD_SHARE)  # a second neck joint halfway to the head
# The spine's joints between the pelvis and the chest, at these shares of the body's path
# (animal rigs bend the back at three or more joints).
SPINE_JOINTS = (("spine_1", 0.25), ("spine", 0.5), ("spine_3", 0.75))
# The tail joint at the tail's root: where its path leaves the body's radius around the
# pelvis, at most this share of the path.
TAIL_ROOT_SHARE = 0.3
# The tail's joints after its root, at these shares of the way from the root to the tip
# (rigs run 4-8 joints to the tip).
TAIL_NAMES, TAIL_JOINT_SHARES = ("tail_1", "tail_mid", "tail_3"), (0.25, 0.5, 0.75)
MIN_TAIL = 0.1  # a tail reaches at least this share of the height
THICKER = 1.2  # a "tail" this many times the head's median radius is the head (the facing flips)
FOOT_SHARE = 0.13  # the foot joint at this share of the hip's height above the ground (rigs: 7-8% H)
KNEE_SHARE = 0.5
UPPER_DEPTH = 0.3  # upper joints this many body radii below the body joint they hang from
THIGH_SHARE = 0.5  # the leg's place along the body is measured above this share of its height
LEG_SIDE_SHARE = 0.6  # the leg's lateral line is measured below this share of its hip height
LEGS = ("front_left", "front_right", "hind_left", "hind_right")
LEG_JOINTS = ("upper", "lower", "hock", "foot", "toe")  # each leg's joints, body -> ground
# The lower joint (elbow or stifle) where the leg leaves the body's underside, kept within
# these shares of the way from the foot joint up to the upper one.
LOWER_RANGE = (0.4, 0.9)
ENDS = frozenset({"head_end", "tail_end"})
# A ground contact whose path up to its junction drops by less than this share of its
# length lies along the floor (a tail): it may be left out of the four legs.
LEG_DROP = 0.5
# A leg pair's lower legs split into two sides, each with at least this share of their
# vertices (at least PAIR_MIN_VERTICES in all), or the pair stays as the axis placed it.
PAIR_SIDE_SHARE = 0.2
PAIR_MIN_VERTICES = 20
TRUNK_TURN_DEG = 30.0  # the legs' own axis is forward when this near the axis's (degrees)
LEG_BAND = 0.2  # ...the legs: the rigged vertices this share of the height above the ground
LEG_BAND_LONG = 1.3  # ...standing at least this many times as long as wide (singular values)
PAIR_ALONG = 0.2  # ...within this share of the way to the other pair's feet, along the body


def build(mesh: Mesh, curve: CurveSkeleton,
          loops: tuple[tuple[int, int], ...] = ()) -> Template | None:
    """The quadruped template, or None when four feet, two leg pairs and a head are not all
    found; ``loops`` are the axis's cut cycles (two legs whose feet touch are cut there)."""
    g = curve_graph(curve)
    up = np.asarray(mesh.up, np.float64)
    verts = np.asarray(mesh.vertices, np.float64)
    h = verts @ up
    ground, height = float(h.min()), max(float(np.ptp(h)), 1e-12)
    extent = float(np.ptp(verts, axis=0).max())
    leaves = [int(n) for n in g.nodes if g.degree(n) == 1]
    feet, copies = _feet(curve, leaves, up, ground, height, CONTACT_APART * max(extent, height),
                         loops)
    spare = copies | {f for f in feet if _lying(g, curve, f, up)}
    legs = [leg for four in itertools.combinations(feet, 4)
            if set(feet) - set(four) <= spare  # a split leg's copy, a tail on the floor
            and (leg := _legs(g, curve, list(four))) is not None]
    if not legs:
        return None
    roots, pairs = min(legs, key=lambda rp: (sum(f in spare - copies for f in rp[0]),
                                             round(_pair_cost(curve, rp[0], rp[1]), 9),
                                             _feet_apart(curve, rp[1])))
    ends = [_outer_root(g, curve, roots, pair, other) for pair, other in
            ((pairs[0], pairs[1]), (pairs[1], pairs[0]))]
    others = [n for n in leaves if n not in roots and n not in copies]  # a floor tail stays
    dist = [nx.single_source_dijkstra_path_length(g, e, weight="length") for e in ends]
    heads = [n for n in others if n in dist[0] and float(np.min([d[n] for d in dist])) >= MIN_TAIL * height]
    if not heads:
        return None
    top = max(heads, key=lambda n: (float(curve.nodes[n] @ up), -n))
    for flip in (False, True):
        side = _Sides(curve, up, pairs, ends, dist, top, flip)
        front = side.front
        hind_end, front_end = ends[1 - front], ends[front]
        hind_pair, front_pair = pairs[1 - front], pairs[front]
        head = _snout(curve, [n for n in heads if side.ahead(n)] or [top], side.body, up)
        tails = [n for n in heads if n != head and not side.ahead(n)]
        tail = min(tails, key=lambda n: (round(_thickness(g, curve, hind_end, n), 12), -n),
                   default=None)  # the thinnest: a hump or a rump's bulge is thick
        if flip or tail is None or (_thickness(g, curve, hind_end, tail)
                                    < THICKER * _thickness(g, curve, front_end, head)):
            break  # else the "tail" is much the thicker: it is the head and neck
    return _assemble(mesh, g, curve, up, ground, hind_end, front_end, hind_pair, front_pair, head,
                     tail)


def _lying(g: nx.Graph, curve: CurveSkeleton, foot: int, up: F64) -> bool:
    """Whether a foot lies along the ground rather than stands on it: its path up to the
    first junction drops by under LEG_DROP of its length (a tail on the floor, not a leg)."""
    node, prev, path = foot, -1, [foot]
    while g.degree(node) <= 2 and len(path) <= g.number_of_nodes():
        nxt = [n for n in g.neighbors(node) if n != prev]
        if not nxt:
            return False
        prev, node = node, int(nxt[0])
        path.append(node)
    limb = limb_path(g, curve, node, foot)
    drop = float((limb.points[0] - limb.points[-1]) @ up)
    return drop < LEG_DROP * float(limb.arc[-1])


def _feet_apart(curve: CurveSkeleton, pairs: tuple[tuple[int, ...], tuple[int, ...]]) -> float:
    """How far apart each pair's two feet stand, summed (side by side is nearest)."""
    return sum(float(np.linalg.norm(curve.nodes[a] - curve.nodes[b])) for a, b in pairs)


@dataclass(frozen=True, slots=True)
class _Sides:
    """Which leg pair is the front one, and which leaves are on its side. The pairs' outer
    roots (``ends``) tell by path length; when one junction holds all four legs (a compact
    body) the ends coincide, and the pairs' feet tell by place along the body instead."""

    curve: CurveSkeleton
    up: F64
    pairs: tuple[tuple[int, ...], tuple[int, ...]]
    ends: list[int]
    dist: list[dict[int, float]]
    top: int  # the highest leaf: the front side's (unless ``flip``)
    flip: bool = False

    @property
    def compact(self) -> bool:
        return self.ends[0] == self.ends[1]

    def _mids(self) -> list[F64]:
        return [np.mean([self.curve.nodes[f] for f in pr], axis=0) for pr in self.pairs]

    @property
    def front(self) -> int:
        if not self.compact:
            near = 0 if self.dist[0][self.top] < self.dist[1][self.top] else 1
        else:
            gaps = [row_norms(horizontal(self.curve.nodes[self.top] - m, self.up)[None])[0]
                    for m in self._mids()]
            near = int(np.argmin(gaps))
        return 1 - near if self.flip else near

    @property
    def body(self) -> F64:
        """(3,) from the hind end towards the front end."""
        f = self.front
        if not self.compact:
            return np.asarray(self.curve.nodes[self.ends[f]] - self.curve.nodes[self.ends[1 - f]])
        mids = self._mids()
        return np.asarray(mids[f] - mids[1 - f])

    def ahead(self, n: int) -> bool:
        """Whether leaf ``n`` is on the front side."""
        f = self.front
        if not self.compact:
            return self.dist[f][n] < self.dist[1 - f][n]
        mids = self._mids()
        return float((self.curve.nodes[n] - 0.5 * (mids[0] + mids[1])) @ self.body) > 0.0


def _thickness(g: nx.Graph, curve: CurveSkeleton, a: int, z: int) -> float:
    """The median axis radius along the path from node ``a`` to leaf ``z``."""
    return float(np.median(limb_path(g, curve, a, z).radius))


def _snout(curve: CurveSkeleton, cands: list[int], body: F64, up: F64) -> int:
    """The head's leaf: of the leaves on the front side (the highest leaf tells which side
    that is), the one reaching farthest forward along the body; ears and horns stand higher
    but not as far forward as the muzzle."""
    ahead = body - float(body @ up) * up
    ahead = ahead / max(float(np.linalg.norm(ahead)), 1e-12)
    return max(cands, key=lambda n: (round(float(curve.nodes[n] @ ahead), 12), -n))


def _feet(curve: CurveSkeleton, leaves: list[int], up: F64, ground: float, height: float,
          tol: float, loops: tuple[tuple[int, int], ...] = ()) -> tuple[list[int], set[int]]:
    """The lowest leaf of each separate ground contact, the copies of split legs, and the
    second end of a loop cut where two feet touch; and which of them are such copies or
    second ends (a leg seen split may be two legs, or one with another behind it)."""
    low = sorted((n for n in leaves if curve.nodes[n] @ up <= ground + GROUND_ZONE * height),
                 key=lambda n: (float(curve.nodes[n] @ up), n))
    copies = {int(new) for new, _ in curve.node_copies}
    copies |= {int(b) for a, b in loops if int(a) in low and int(b) in low}
    feet: list[int] = []
    for n in low:
        if n in copies or all(np.linalg.norm(curve.nodes[n] - curve.nodes[m]) >= tol
                              for m in feet if m not in copies):
            feet.append(n)
    return feet, copies & set(feet)


def _legs(g: nx.Graph, curve: CurveSkeleton, feet: list[int]
          ) -> tuple[dict[int, int], tuple[tuple[int, ...], tuple[int, ...]]] | None:
    """Each foot's root on the body and the feet's best split into two pairs (nearest roots,
    then feet side by side), or None when the four feet are not all connected."""
    if not all(nx.has_path(g, feet[0], f) for f in feet[1:]):
        return None
    steiner = set().union(*(nx.shortest_path(g, a, b, weight="length")
                            for a, b in itertools.combinations(feet, 2)))
    sub = g.subgraph(steiner)
    roots = {f: _root(g, sub, f, feet) for f in feet}
    pairs = min((((feet[0], x), tuple(y for y in feet[1:] if y != x)) for x in feet[1:]),
                key=lambda pr: (round(_pair_cost(curve, roots, pr), 9), _feet_apart(curve, pr)))
    return roots, pairs


def _root(g: nx.Graph, sub: nx.Graph, foot: int, feet: list[int]) -> int:
    """Where a foot's leg joins the body: the first node on its way to the other feet
    where the feet's connecting tree branches."""
    other = next(f for f in feet if f != foot)
    for n in nx.shortest_path(g, foot, other, weight="length")[1:]:
        if sub.degree(n) >= 3:
            return int(n)
    return int(other)


def _pair_cost(curve: CurveSkeleton, roots: dict[int, int],
               pairs: tuple[tuple[int, ...], tuple[int, ...]]) -> float:
    return sum(float(np.linalg.norm(curve.nodes[roots[a]] - curve.nodes[roots[b]]))
               for a, b in pairs)


def _outer_root(g: nx.Graph, curve: CurveSkeleton, roots: dict[int, int],
                pair: tuple[int, ...], other: tuple[int, ...]) -> int:
    """Of a pair's two roots, the one farther from the other pair (the body's end)."""
    target = roots[other[0]]

    def far(n: int) -> float:
        return float(nx.shortest_path_length(g, n, target, weight="length"))

    return max((roots[f] for f in pair), key=lambda n: (far(n), -n))


def _assemble(mesh: Mesh, g: nx.Graph, curve: CurveSkeleton, up: F64, ground: float, hind_end: int,
              front_end: int, hind_pair: tuple[int, ...], front_pair: tuple[int, ...],
              head: int, tail: int | None) -> Template:
    """Template joints in parent-first order, and the curve branches each chain claims."""
    body = (limb_path(g, curve, hind_end, front_end) if hind_end != front_end
            else _across(g, curve, hind_end, hind_pair, front_pair, up))
    forward = _trunk_axis(mesh, up, unit(horizontal(body.points[-1] - body.points[0], up)))
    left = unit(np.cross(up, forward))
    centre = body.at(0.5 * float(body.arc[-1]))
    bl = float(body.arc[-1])
    axis_pos = {"pelvis": body.points[0],
                **{name: body.at(k * bl) for name, k in SPINE_JOINTS},
                "chest": body.points[-1]}
    back = _BackLine(mesh, up, float(np.median(body.radius)))
    pos: dict[str, F64] = {k: back.middle(p) for k, p in axis_pos.items()}
    parent: dict[str, str | None] = {"pelvis": None, "spine_1": "pelvis", "spine": "spine_1",
                                     "spine_3": "spine", "chest": "spine_3"}
    chains: dict[str, list[str]] = {"body": ["pelvis", "spine_1", "spine", "spine_3", "chest"]}
    paths: list[tuple[str, LimbPath]] = [("body", body)]
    hp = limb_path(g, curve, front_end, head)
    hl = float(hp.arc[-1])
    pos.update(neck=hp.at(NECK_SHARE * hl), neck_2=hp.at(NECK_2_SHARE * hl),
               head=hp.at(HEAD_SHARE * hl), head_end=hp.points[-1])
    parent.update(neck="chest", neck_2="neck", head="neck_2", head_end="head")
    chains["head"] = ["chest", "neck", "neck_2", "head", "head_end"]
    paths.append(("head", hp))
    if tail is not None:
        tp = limb_path(g, curve, hind_end, tail)
        tl = float(tp.arc[-1])
        s0 = _root_arc(tp, TAIL_ROOT_SHARE * tl)
        pos["tail"] = back.middle(tp.at(s0))
        pos.update({n: tp.at(s0 + k * (tl - s0))
                    for n, k in zip(TAIL_NAMES, TAIL_JOINT_SHARES, strict=True)})
        pos["tail_end"] = tp.points[-1]
        chains["tail"] = ["pelvis", "tail", *TAIL_NAMES, "tail_end"]
        parent.update(dict(itertools.pairwise(chains["tail"][::-1])))
        paths.append(("tail", tp))
    for where, pair, base in (("front", front_pair, "chest"), ("hind", hind_pair, "pelvis")):
        base_node = front_end if where == "front" else hind_end
        paths_of = [limb_path(g, curve, base_node, foot) for foot in pair]
        placed = [_place_leg(lp, up, ground, pos[base], left, back.radius) for lp in paths_of]
        for leg, joints, lp in sorted(zip(_sides(where, placed, centre, left), placed, paths_of,
                                          strict=True), key=lambda t: t[0]):
            for k, p in joints.items():
                pos[f"{leg}_{k}"] = p
            parent.update({f"{leg}_upper": base, f"{leg}_lower": f"{leg}_upper",
                           f"{leg}_hock": f"{leg}_lower", f"{leg}_foot": f"{leg}_hock",
                           f"{leg}_toe": f"{leg}_foot"})
            chains[leg] = [base] + [f"{leg}_{k}" for k in LEG_JOINTS]
            paths.append((leg, lp))
    _spread_pairs(mesh, up, left, pos)
    _centre_body(pos, left)
    bones = list(pos)
    index = {b: i for i, b in enumerate(bones)}
    branch_chain: dict[int, str] = {}
    claimed: set[int] = set()
    for name, path in paths:
        for b in path.branches:
            branch_chain.setdefault(b, name)
        claimed |= set(path.nodes)
    return Template(
        bones=tuple(bones), positions=np.array([pos[b] for b in bones], np.float64),
        parents=np.array([-1 if parent[b] is None else index[str(parent[b])] for b in bones],
                         np.int64),
        chains={k: [index[b] for b in v] for k, v in chains.items()},
        branch_chain=branch_chain, claimed_nodes=frozenset(claimed), forward=forward,
        evidence={"cues": {"head_end": "front"}, "confidence": 1.0 if tail is not None else 0.5,
                  "left_axis": left},
        standard=tuple(bones), ends=ENDS, kind="quadruped",
    )


def _sides(where: str, legs: list[dict[str, F64]], centre: F64, left: F64) -> list[str]:
    """Names of a pair's placed legs, in order: of two, the one whose knee and foot stand
    further along ``left`` is the left leg, whichever side of the body line both stand (a
    forward a little off the body's turns a pair to one side); a lone leg by its side."""
    offset = [float((0.5 * (leg["lower"] + leg["foot"]) - centre) @ left) for leg in legs]
    if len(legs) == 2:
        first = "left" if offset[0] >= offset[1] else "right"
        other = "right" if first == "left" else "left"
        return [f"{where}_{first}", f"{where}_{other}"]
    return [f"{where}_{'left' if o > 0 else 'right'}" for o in offset]


def _trunk_axis(mesh: Mesh, up: F64, forward: F64) -> F64:
    """Forward along the body's own length: the principal horizontal direction of the rigged
    vertices within LEG_BAND of the height above the ground (the four lower legs, which
    stand in a rectangle longer than it is wide), signed as ``forward`` (the axis's hind end
    to its front end, which a leg lifted to the wrong depth turns aside); ``forward`` itself
    where that band is not LEG_BAND_LONG times as long as it is wide or the two directions
    differ by more than TRUNK_TURN_DEG."""
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    h = verts @ up
    low = verts[h <= float(h.min()) + LEG_BAND * max(float(np.ptp(h)), 1e-12)]
    if len(low) < PAIR_MIN_VERTICES:
        return forward
    flat = low - np.outer(low @ up, up)
    flat = flat - flat.mean(axis=0)
    _, sv, vt = np.linalg.svd(flat[:: max(1, len(flat) // 20000)], full_matrices=False)
    if sv[0] < LEG_BAND_LONG * sv[1]:
        return forward
    axis = unit(horizontal(vt[0], up))
    if float(axis @ forward) < 0.0:
        axis = -axis
    return axis if float(axis @ forward) >= np.cos(np.deg2rad(TRUNK_TURN_DEG)) else forward


def _spread_pairs(mesh: Mesh, up: F64, left: F64, pos: dict[str, F64]) -> None:
    """Move the two legs of a pair that stand on one side of the mesh (seen one behind the
    other, the lifting left both at one depth) onto their own sides: the lower legs'
    vertices (below the pair's lower joints, within PAIR_ALONG of its feet along the body)
    split at the middle of their sideways extent, and each leg's joints move onto the median
    of its side's half. A pair already on the two sides, or whose halves hold under
    PAIR_SIDE_SHARE of those vertices each, is left as placed."""
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    ahead = np.cross(left, up)
    feet = {w: np.mean([pos[f"{w}_{s}_foot"] @ ahead for s in ("left", "right")])
            for w in ("front", "hind")}
    along, lateral, height = verts @ ahead, verts @ left, verts @ up
    for where, other in (("front", "hind"), ("hind", "front")):
        legs = [f"{where}_left", f"{where}_right"]
        top = min(float(pos[f"{leg}_lower"] @ up) for leg in legs)
        near = np.abs(along - feet[where]) <= PAIR_ALONG * abs(feet[where] - feet[other])
        lat = lateral[near & (height <= top)]
        if len(lat) < PAIR_MIN_VERTICES:
            continue
        mid = 0.5 * (float(lat.min()) + float(lat.max()))
        halves = (lat[lat >= mid], lat[lat < mid])
        if min(len(h) for h in halves) < PAIR_SIDE_SHARE * len(lat):
            continue
        now = [0.5 * float((pos[f"{leg}_lower"] + pos[f"{leg}_foot"]) @ left) for leg in legs]
        if (now[0] - mid) * (now[1] - mid) < 0.0:
            continue  # on the two sides already
        for leg, half, at in zip(legs, halves, now, strict=True):
            shift = (float(np.median(half)) - at) * left
            for k in LEG_JOINTS:
                pos[f"{leg}_{k}"] = pos[f"{leg}_{k}"] + shift


def _centre_body(pos: dict[str, F64], left: F64) -> None:
    """Move the pelvis, spine and chest sideways onto the mid-plane between the legs: the
    pelvis midway between the hind legs' upper joints, the chest between the front legs',
    the spine joints between both pairs at their shares (the axis's body path may run along
    one side's legs)."""
    mids = {}
    for where, joint in (("hind", "pelvis"), ("front", "chest")):
        uppers = [pos[f"{where}_{side}_upper"] for side in ("left", "right")
                  if f"{where}_{side}_upper" in pos]
        if len(uppers) == 2:
            mids[joint] = 0.5 * float((uppers[0] + uppers[1]) @ left)
    if len(mids) == 2:
        for joint, k in SPINE_JOINTS:
            mids[joint] = (1.0 - k) * mids["pelvis"] + k * mids["chest"]
    for joint, lateral in mids.items():
        pos[joint] = pos[joint] + (lateral - float(pos[joint] @ left)) * left


@dataclass(frozen=True, slots=True)
class _BackLine:
    """The top of the body (the rigged vertices' highest point near a place)."""

    mesh: Mesh
    up: F64
    radius: float  # the body's axis radius (half its depth, seen from the side)

    def middle(self, p: F64) -> F64:
        """``p`` raised, where it lies lower, to the body's middle above it: a body radius
        under the back (the highest vertex within half a radius horizontally)."""
        verts = np.asarray(self.mesh.vertices, np.float64)[np.asarray(self.mesh.rig_mask, bool)]
        near = row_norms(horizontal(verts - p, self.up)) <= 0.5 * self.radius
        if not near.any():
            return p
        target = float((verts[near] @ self.up).max()) - self.radius
        return p + max(target - float(p @ self.up), 0.0) * self.up


def _across(g: nx.Graph, curve: CurveSkeleton, node: int, hind: tuple[int, ...],
            front: tuple[int, ...], up: F64, samples: int = 16) -> LimbPath:
    """A straight body through junction ``node``, which holds all four legs: from over the
    hind feet to over the front feet, at the junction's height, with its radius."""
    c = np.asarray(curve.nodes[node], np.float64)
    a, z = (c + horizontal(np.mean([curve.nodes[f] for f in pr], axis=0) - c, up)
            for pr in (hind, front))
    t = np.linspace(0.0, 1.0, samples)[:, None]
    return LimbPath(a + t * (z - a), np.full(samples, _node_radius(g, curve, node)), [], [node],
                    [0])


def _node_radius(g: nx.Graph, curve: CurveSkeleton, node: int) -> float:
    """The axis radius at ``node``: the largest of its branches' radii at that end."""
    rads = [0.0]
    for _, _, b in g.edges(node, data="branch"):
        r = np.asarray(curve.branch_radius[int(b)], np.float64)
        if len(r):
            rads.append(float(r[0] if int(curve.branch_nodes[int(b), 0]) == node else r[-1]))
    return max(rads)


def _root_arc(path: LimbPath, limit: float) -> float:
    """Arc length where ``path`` leaves the body: its first point farther from its start than
    the axis radius there (at most ``limit``)."""
    r0 = float(path.radius[0]) if len(path.radius) else 0.0
    out = np.flatnonzero(np.linalg.norm(path.points - path.points[0], axis=1) > r0)
    return min(float(path.arc[out[0]]) if len(out) else 0.0, limit)


def _place_leg(leg: LimbPath, up: F64, ground: float, base: F64, left: F64,
               body_r: float) -> dict[str, F64]:
    """Upper (hip or shoulder), lower, hock, foot and toe (the tip) joints of a leg path
    running body -> foot. The lower joint is where the leg leaves the body: at the body's
    underside (``body_r``, the body axis's radius, under the body joint) or where the path
    leaves its junction, whichever is lower, kept within ``LOWER_RANGE``; the hock is the
    middle joint from there to the foot. The upper joint is the leg's root inside the body:
    ``UPPER_DEPTH`` body radii (the axis radius where the leg joins) below the body joint it
    hangs from (never below where the leg leaves the body), on the leg's own line: the median lateral offset
    of its lower part (so that two legs seen one behind the other get one each) and the
    median offset along the body of its upper part (the junction can sit off the leg)."""
    limb = leg.after_root()
    top = float(leg.points[0] @ up)
    r0 = float(leg.radius[0]) if len(leg.radius) else 0.0
    start = point_at_height(limb, top - 0.5 * r0, up) if r0 > 0 else limb.points[0]
    h = limb.points @ up
    start_h = float(start @ up)
    low = (h <= ground + LEG_SIDE_SHARE * (start_h - ground)) & (h >= ground)
    lateral = float(np.median((limb.points[low] - base) @ left)) if low.any() else 0.0
    ahead = np.cross(left, up)
    high = (h <= start_h) & (h >= ground + THIGH_SHARE * (start_h - ground))
    along = float(np.median((limb.points[high] - base) @ ahead)) if high.any() else 0.0
    base_h = float(base @ up)
    upper = start + max(base_h - UPPER_DEPTH * r0 - start_h, 0.0) * up
    upper = upper + (lateral - float((upper - base) @ left)) * left
    upper = upper + (along - float((upper - base) @ ahead)) * ahead
    upper_h = float(upper @ up)
    s0 = _arc_near(limb, start)
    foot_h = ground + FOOT_SHARE * (upper_h - ground)
    foot = point_at_height(limb, foot_h, up)
    s1 = _arc_near(limb, foot)
    lo, hi = (foot_h + k * (upper_h - foot_h) for k in LOWER_RANGE)
    lower = point_at_height(limb, float(np.clip(min(base_h - body_r, start_h), lo, hi)), up)
    sl = _arc_near(limb, lower)
    if not s0 <= sl < s1:  # a leg that climbs back up: no underside to find on it
        sl = s0 + LOWER_RANGE[0] * (s1 - s0)
        lower = limb.at(sl)
    lower = lower + (lateral - float((lower - base) @ left)) * left  # off a junction's midline
    hock = middle(limb, sl, s1, KNEE_SHARE) if s1 > sl else limb.at(0.5 * float(limb.arc[-1]))
    toe = limb.points[-1]
    toe = toe + float((foot - toe) @ left) * left  # a hidden leg's tip node is its twin's
    return {"upper": upper, "lower": lower, "hock": hock, "foot": foot, "toe": toe}


def _arc_near(path: LimbPath, p: F64) -> float:
    """Arc length of the path point nearest ``p``."""
    return float(path.arc[int(np.argmin(np.linalg.norm(path.points - p, axis=1)))])
