"""Biped torso rebuild on the chordal axis: legs, crotch, pelvis, spine, neck and head.

A figure seen upright with two legs standing apart, a gap between them that opens
downwards (the crotch), and a head leaf above it gets its torso axis replaced by a straight
pelvis -> chest -> neck line, and every limb is reattached to that spine. All fractions
below are of the outline's height ``h`` or width ``w`` in the view, unless stated.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely
from scipy.spatial import cKDTree

from autoragdoll.pipeline.axis_graph import AxisGraph, leaf_chain, node_radius
from autoragdoll.pipeline.results import F64, Silhouette

LEG_ZONE = 0.3  # legs end in the lowest 30% of the height, the head in the highest 30%
FOOT_ZONE = 0.12  # leaves this low stand on the ground
NECK_SEARCH = (0.35, 0.92)  # neck height range, as shares of pelvis -> head top
NECK_SAMPLES = 40
HEAD_LEAN = 0.35  # a biped's head is within ~19 degrees of the vertical above its crotch
CHEST_RANGE = (0.5, 0.9)  # the chest sits in this part of the pelvis -> neck line
CHEST_DEFAULT = 0.75  # ... at 75% of it when no arm root tells
GAP_CLOSE = 0.03  # gaps narrower than 2 x this share of the height are closed for that test
SPINE_INSIDE = 0.95  # share of the straight pelvis-neck line that must lie in the outline
MAX_STANCE = 0.55  # a biped's legs stand closer together than this share of its height
#   (measured at the top of the foot zone: toes may splay)
TORSO_GROW = 1.15  # torso region: inscribed disks along the spine, grown by 15%
UPRIGHT_VIEW = 0.7  # |cos| between up and image +y above which a biped can be recognised
SIDE_APART = 0.05  # two leaves this share of the width apart sideways are distinct feet
HEAD_MARGIN_STANCE = 0.25  # the head leaf lies over the feet's span widened by this share
HEAD_MARGIN_WIDTH = 0.15  # ... of the stance, or by this share of the width if more
HEAD_RISE = 0.3  # the head's chain points up: the y of its unit direction exceeds this
ABOVE_HEAD = 0.1  # a leaf this far above the head must be a raised arm, or not a biped
HEAD_OVER_CROTCH = 0.25  # the head is at least this far above the crotch
CROTCH_BOX_PAD = 0.01  # the box between the feet reaches this far below the outline
CROTCH_OPEN = 0.02  # a gap opening downwards starts within this of the outline's bottom
CROTCH_FLAT = 0.02  # a gap's top points within this of its highest form its flat top
CROTCH_MIN = 0.05  # the crotch is at least this high
TIP_GAP = 0.25  # a piece apart from the torso extends a limb whose end is this much nearer


@dataclass(frozen=True, slots=True)
class Torso:
    """Roles found on the rebuilt graph (node -> "pelvis", "chest", "neck", "head",
    "foot_l", "foot_r", "limb_root") and the spine's nodes."""

    roles: dict[int, str]
    spine_nodes: set[int]
    firm: bool = True  # a crotch gap and a head leaf pointing up, not their weaker cues


def rebuild(graph: AxisGraph, sil: Silhouette, *, up_alignment: float,
            spacing: float) -> Torso | None:
    """Rebuild a biped's torso in ``graph`` (in place); None, and no change, if it is not one.

    ``up_alignment`` is |cos| between the mesh's up axis and the image's +y: a biped is only
    recognised when seen upright.
    """
    if up_alignment < UPRIGHT_VIEW:
        return None
    humanoid = _humanoid_frame(graph, sil)
    spine_line = None if humanoid is None else _spine_line(graph, sil, humanoid, spacing)
    if humanoid is None or spine_line is None:
        return None
    roles, spine_nodes = _rebuild_torso(graph, sil, humanoid, spine_line)
    return Torso(roles, spine_nodes, humanoid.firm)


@dataclass(frozen=True, slots=True)
class _Humanoid:
    legs: tuple[int, int]
    head: int
    crotch: F64  # (2,)
    firm: bool = True


def _leaf_direction(g: nx.Graph, pos: dict[int, F64], leaf: int) -> F64:
    """Unit vector from a leaf's chain root to the leaf."""
    d = pos[leaf] - pos[leaf_chain(g, leaf)[-1]]
    return np.asarray(d / max(float(np.linalg.norm(d)), 1e-12), np.float64)


def _humanoid_frame(graph: AxisGraph, sil: Silhouette) -> _Humanoid | None:
    """Find two legs with a crotch between them and a head above: a biped seen upright."""
    g, pos = graph.g, graph.pos
    leaves = sorted(n for n in g.nodes if g.degree(n) == 1)
    if len(leaves) < 3:
        return None
    minx, miny, maxx, maxy = sil.geometry.bounds
    h, w = maxy - miny, maxx - minx
    toes = _toe_leaves(g, pos, leaves, miny + FOOT_ZONE * h)
    feet = [n for n in leaves if pos[n][1] < miny + FOOT_ZONE * h and n not in toes]
    if len(_distinct(feet, pos, SIDE_APART * w)) > 2:  # four feet on the ground: not a biped
        return None
    low = [n for n in leaves if pos[n][1] < miny + LEG_ZONE * h and n not in toes
           and _leaf_direction(g, pos, n)[1] < 0.0]
    low.sort(key=lambda n: pos[n][1])
    legs = _leg_pair(low, pos, w)
    if legs is None:
        return None
    lx = sorted((pos[legs[0]][0], pos[legs[1]][0]))
    ankle = miny + FOOT_ZONE * h
    ax = sorted(_above(g, pos, leg, ankle)[0] for leg in legs)
    if ax[1] - ax[0] > MAX_STANCE * h:  # legs this far apart are fore and hind legs
        return None
    crotch = _crotch(sil, lx, miny, maxy)
    gap = crotch is not None
    if crotch is None:
        crotch = _joined_crotch(g, pos, legs, sil, lx, miny, maxy)
    if crotch is None:
        return None
    margin = max(HEAD_MARGIN_STANCE * (lx[1] - lx[0]), HEAD_MARGIN_WIDTH * w)
    tops = [n for n in leaves if n not in legs and pos[n][1] > maxy - LEG_ZONE * h
            and lx[0] - margin <= pos[n][0] <= lx[1] + margin]
    rise = {n: float(_leaf_direction(g, pos, n)[1]) for n in tops}
    # a wide head (a hat's brim, a helmet) ends in leaves at its corners, whose short chains
    # point sideways from a junction inside the head: they count when no leaf points up
    up = [n for n in tops if rise[n] > HEAD_RISE]
    heads = up or [n for n in tops if rise[n] > -HEAD_RISE]
    if not heads:
        return None
    head = max(heads, key=lambda n: pos[n][1])
    top = max(leaves, key=lambda n: pos[n][1])
    if top != head and pos[top][1] > pos[head][1] + ABOVE_HEAD * h and not _is_raised_arm(pos, top, lx):
        return None
    if pos[head][1] < crotch[1] + HEAD_OVER_CROTCH * h:
        return None
    centre = np.mean([pos[n] for n in leaf_chain(g, head)], axis=0)  # a boxy head's leaf
    if abs(centre[0] - crotch[0]) > HEAD_LEAN * (centre[1] - crotch[1]):  # sits at a corner
        return None  # a head far forward of the hips: a camel or a horse, not a biped
    return _Humanoid(legs=legs, head=head, crotch=crotch, firm=gap and bool(up))


def _toe_leaves(g: nx.Graph, pos: dict[int, F64], leaves: list[int], top: float) -> set[int]:
    """Leaves that are a second corner of one foot: every leaf but the lowest of those whose
    chains meet at one junction below ``top`` (a boxy shoe's toe and heel)."""
    by_root: dict[int, list[int]] = {}
    for n in leaves:
        root = leaf_chain(g, n)[-1]
        if pos[n][1] < top and pos[root][1] < top and g.degree(root) >= 3:
            by_root.setdefault(root, []).append(n)
    out: set[int] = set()
    for group in by_root.values():
        group.sort(key=lambda n: (pos[n][1], n))
        out.update(group[1:])
    return out


def _above(g: nx.Graph, pos: dict[int, F64], leaf: int, y: float) -> F64:
    """The first node of a leaf's chain at or above height ``y`` (the chain's last node if
    none is): where a leg stands, measured above its foot, which may splay sideways."""
    chain = leaf_chain(g, leaf)
    return next((pos[n] for n in chain if pos[n][1] >= y), pos[chain[-1]])


def _distinct(nodes: list[int], pos: dict[int, F64], tol: float) -> list[int]:
    """Nodes at least ``tol`` apart (cycle cuts leave twin leaves at one place)."""
    out: list[int] = []
    for n in nodes:
        if all(np.linalg.norm(pos[n] - pos[m]) >= tol for m in out):
            out.append(n)
    return out


def _is_raised_arm(pos: dict[int, F64], leaf: int, legs_x: list[float]) -> bool:
    """A leaf above the head counts as a raised hand when it lies beside the legs' span."""
    return not legs_x[0] <= pos[leaf][0] <= legs_x[1]


def _leg_pair(low: list[int], pos: dict[int, F64], width: float) -> tuple[int, int] | None:
    """The two lowest leaves that stand apart sideways, left (smaller x) first."""
    for i, a in enumerate(low):
        for b in low[i + 1:]:
            if abs(pos[a][0] - pos[b][0]) > SIDE_APART * width:
                return (a, b) if pos[a][0] < pos[b][0] else (b, a)
    return None


def _crotch(sil: Silhouette, legs_x: list[float], miny: float, maxy: float,
            lowest: float = CROTCH_MIN) -> F64 | None:
    """Top of the gap between the legs: the highest point of the empty region that opens
    downwards between the two feet (robust to a trunk or a tail hanging in between), at
    least ``lowest`` of the height up."""
    h = maxy - miny
    box = shapely.box(legs_x[0], miny - CROTCH_BOX_PAD * h, legs_x[1], maxy)
    gap = box.difference(sil.geometry)
    parts = getattr(gap, "geoms", [gap])
    best: F64 | None = None
    for part in parts:
        if part.is_empty or part.bounds[1] > miny + CROTCH_OPEN * h:
            continue
        xy = shapely.get_coordinates(part.exterior)
        ymax = float(xy[:, 1].max())
        flat = xy[xy[:, 1] >= ymax - CROTCH_FLAT * h]  # a flat-topped gap: take its middle
        top = np.array([0.5 * (flat[:, 0].min() + flat[:, 0].max()), ymax])
        if top[1] > miny + lowest * h and (best is None or top[1] > best[1]):
            best = top
    return best


def _joined_crotch(g: nx.Graph, pos: dict[int, F64], legs: tuple[int, int], sil: Silhouette,
                   legs_x: list[float], miny: float, maxy: float) -> F64 | None:
    """Where legs that touch part (a stocky figure's legs side by side, the outline only
    notched between the feet): the junction their two chains meet at, low in the figure,
    above a notch that opens between the feet; None otherwise."""
    roots = {leaf_chain(g, leg)[-1] for leg in legs}
    if len(roots) != 1:
        return None
    root = pos[roots.pop()]
    if root[1] > miny + LEG_ZONE * (maxy - miny) or not legs_x[0] < root[0] < legs_x[1]:
        return None
    notch = _crotch(sil, legs_x, miny, maxy, lowest=0.0)
    return None if notch is None or notch[1] >= root[1] else root


def _spine_line(graph: AxisGraph, sil: Silhouette, hm: _Humanoid, spacing: float) -> F64 | None:
    """Points from the pelvis (above the crotch) to the neck, or None when that line leaves
    the outline: a biped's spine runs inside its torso, a camel's belly-to-head line not."""
    pos = graph.pos
    boundary = sil.geometry.boundary
    leg_r = float(np.median(node_radius(graph, list(hm.legs), boundary)))
    pelvis = hm.crotch + np.array([0.0, max(leg_r, spacing)])
    neck = _neck_by_width(sil, pelvis, pos[hm.head])
    if neck is None:
        neck = _neck_point(graph, hm.head, boundary)
    if neck[1] <= pelvis[1]:
        neck = np.array([pelvis[0], pos[hm.head][1] - 2 * leg_r])
    pts = _segment(pelvis, neck, spacing)
    _, miny, _, maxy = sil.geometry.bounds
    gap = GAP_CLOSE * (maxy - miny)  # parts a hair apart (a robot's neck) count as one body
    closed = sil.geometry.buffer(gap).buffer(-gap)
    inside = shapely.contains_xy(closed, pts[:, 0], pts[:, 1])
    return pts if float(np.mean(inside)) >= SPINE_INSIDE else None


def _rebuild_torso(graph: AxisGraph, sil: Silhouette, hm: _Humanoid,
                   spine_pts: F64) -> tuple[dict[int, str], set[int]]:
    """Replace the torso part of the axis by pelvis -> chest -> neck and reattach limbs."""
    g, pos = graph.g, graph.pos
    boundary = sil.geometry.boundary
    radius = np.asarray(shapely.distance(shapely.points(spine_pts), boundary), np.float64)
    torso = shapely.union_all(shapely.buffer(shapely.points(spine_pts), radius * TORSO_GROW))
    inside = {n for n in g.nodes if torso.contains(shapely.Point(pos[n]))} - {hm.head, *hm.legs}
    cut = {nb for n in inside for nb in g.neighbors(n) if nb not in inside}
    g.remove_nodes_from(inside)
    spine_ids = [graph.add(p) for p in spine_pts]
    nx.add_path(g, spine_ids)
    pelvis_id, neck_id = spine_ids[0], spine_ids[-1]
    limbs = [(c, _entry(graph, c, cut, hm, spine_pts)) for c in
             sorted(sorted(c) for c in nx.connected_components(g) if pelvis_id not in c)]
    chest_id = spine_ids[_chest_index(spine_pts, [pos[e] for c, e in limbs
                                                  if not {hm.head, *hm.legs} & set(c)])]
    roles = {pelvis_id: "pelvis", neck_id: "neck", chest_id: "chest", hm.head: "head",
             hm.legs[0]: "foot_r", hm.legs[1]: "foot_l"}
    for comp, entry in limbs:
        tip = _limb_tip(graph, comp, cut, hm, [c for c, _ in limbs if c is not comp], spine_pts)
        if tip is not None:  # a piece beyond another limb's end (a fingertip past a gap)
            g.add_edge(*tip)
            continue
        g.add_edge(entry, _attach_target(graph, set(comp), entry, hm, spine_ids, chest_id))
        roles.setdefault(entry, "limb_root")
    _drop_floating(graph, pelvis_id)
    return roles, set(spine_ids)


def _chest_index(spine: F64, arm_roots: list[F64]) -> int:
    """Spine index of the chest: level with the upper limbs' roots, else 75% up."""
    last = len(spine) - 1
    lo, hi = int(round(CHEST_RANGE[0] * last)), int(round(CHEST_RANGE[1] * last))
    upper = [p[1] for p in arm_roots if p[1] > spine[last // 2][1]]
    if not upper:
        return int(round(CHEST_DEFAULT * last))
    k = int(np.argmin(np.abs(spine[:, 1] - float(np.median(upper)))))
    return min(max(k, lo), hi)


def _entry(graph: AxisGraph, comp: list[int], cut: set[int], hm: _Humanoid, spine: F64) -> int:
    """The node where a limb joins the torso: where the old axis entered it (its highest such
    end, so a hanging arm joins at the shoulder, not at the hand resting on the hip), else
    its end nearest the spine."""
    g, pos = graph.g, graph.pos
    entries = [n for n in comp if n in cut]
    if entries and hm.head not in comp and not {*hm.legs} & set(comp):
        return max(entries, key=lambda n: (pos[n][1], -n))
    cand = [n for n in comp if (g.degree(n) <= 1 or len(comp) <= 2)
            and n not in (hm.head, *hm.legs)] or list(comp)
    return min(cand, key=lambda n: (float(np.min(np.linalg.norm(spine - pos[n], axis=1))), n))


def _limb_tip(graph: AxisGraph, comp: list[int], cut: set[int], hm: _Humanoid,
              others: list[list[int]], spine: F64) -> tuple[int, int] | None:
    """(node of ``comp``, leaf of another limb) joining a piece that never touched the torso
    (the outline's gap set it apart) to the end of another limb, when that end is nearer to
    it than TIP_GAP times the spine is: the rest of a hand or foot beyond a gap; else None."""
    g, pos = graph.g, graph.pos
    if set(comp) & cut or {hm.head, *hm.legs} & set(comp):
        return None
    leaves = [n for c in others for n in c if g.degree(n) == 1 and n not in cut]
    if not leaves:
        return None
    mine = np.array([pos[n] for n in comp])
    d, i = cKDTree(np.array([pos[n] for n in leaves])).query(mine)
    k = int(np.argmin(d))
    to_spine = float(np.min(np.linalg.norm(mine[:, None] - spine[None], axis=2)))
    return (comp[k], leaves[int(i[k])]) if float(d[k]) < TIP_GAP * to_spine else None


def _attach_target(graph: AxisGraph, comp: set[int], entry: int, hm: _Humanoid, spine: list[int],
                   chest: int) -> int:
    """Spine node a limb hangs from: legs at the pelvis, the head at the neck, horns and ears
    nearer the neck than the chest at the neck, arms at the chest, others where they are."""
    if hm.head in comp:
        return spine[-1]
    if {*hm.legs} & comp:
        return spine[0]
    spine_p = np.array([graph.pos[s] for s in spine])
    k = int(np.argmin(np.linalg.norm(spine_p - graph.pos[entry], axis=1)))
    c = spine.index(chest)
    if k > (c + len(spine) - 1) / 2.0:
        return spine[-1]
    if k >= c - len(spine) // 4:
        return chest
    return spine[k]


def _neck_by_width(sil: Silhouette, pelvis: F64, head: F64) -> F64 | None:
    """The narrowest horizontal chord of the outline between the shoulders and the head top,
    searched along the vertical through the pelvis: the neck."""
    lo = pelvis[1] + NECK_SEARCH[0] * (head[1] - pelvis[1])
    hi = pelvis[1] + NECK_SEARCH[1] * (head[1] - pelvis[1])
    if hi <= lo:
        return None
    minx, _, maxx, _ = sil.geometry.bounds
    best: tuple[float, F64] | None = None
    for y in np.linspace(lo, hi, NECK_SAMPLES):
        chord = sil.geometry.intersection(shapely.LineString([(minx - 1, y), (maxx + 1, y)]))
        for seg in getattr(chord, "geoms", [chord]):
            xs = shapely.get_coordinates(seg)[:, 0]
            if len(xs) >= 2 and xs.min() <= pelvis[0] <= xs.max():
                width = float(xs.max() - xs.min())
                if best is None or width < best[0]:
                    best = (width, np.array([0.5 * (xs.min() + xs.max()), y]))
    return None if best is None else best[1]


def _neck_point(graph: AxisGraph, head: int, boundary: object) -> F64:
    """Narrowest point of the head's chain below the head: the neck."""
    path = leaf_chain(graph.g, head)
    if len(path) < 3:
        return np.asarray(graph.pos[path[-1]], np.float64)
    r = node_radius(graph, path, boundary)
    k = len(path) // 4 + int(np.argmin(r[len(path) // 4:]))
    return np.asarray(graph.pos[path[k]], np.float64)


def _segment(a: F64, b: F64, spacing: float) -> F64:
    """Points from a to b about ``spacing`` apart (at least 4)."""
    k = max(4, int(np.ceil(np.linalg.norm(b - a) / max(spacing, 1e-12))) + 1)
    return np.asarray(a[None] + np.linspace(0.0, 1.0, k)[:, None] * (b - a)[None], np.float64)


def _drop_floating(graph: AxisGraph, keep: int) -> None:
    """Remove every node not connected to ``keep``."""
    comp = nx.node_connected_component(graph.g, keep)
    graph.g.remove_nodes_from([n for n in list(graph.g.nodes) if n not in comp])
