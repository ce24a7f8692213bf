"""Chordal axis of the triangulated outline: pruned, acyclic, with a spine for humanoids.

The raw axis joins the midpoints of interior edges through sleeve triangles and meets at
junction-triangle centroids (Pan et al. 2009, after Igarashi et al. 1999). Terminal regions
are fan-pruned as in Teddy, short leaf axes are dropped (the 2014 report's rule), nearby
junctions are merged, cycles are cut at their narrowest point, and a humanoid's torso is
rebuilt from legs, crotch, pelvis and neck so that it always gets a spine.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
import shapely
from scipy.spatial import cKDTree

from autoragdoll.pipeline.errors import DegenerateSkeleton
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import (
    F64,
    JUNCTION,
    SLEEVE,
    TERMINAL,
    ChordalAxis,
    Silhouette,
    Triangulation,
    frozen_array,
)

STAGE = "chordal_axis"
TEDDY_SLACK = 1.0  # circle test: points within SLACK x half the edge length
SMOOTH_ITERATIONS = 4
LEG_ZONE = 0.3  # legs end in the lowest 30% of the height, the head in the highest 30%
FOOT_ZONE = 0.12  # leaves this low stand on the ground
NECK_SEARCH = (0.35, 0.92)  # neck height range, as shares of pelvis -> head top
NECK_SAMPLES = 40
HEAD_LEAN = 0.35  # a biped's head is within ~19 degrees of the vertical above its crotch
CHEST_RANGE = (0.5, 0.9)  # the chest sits in this part of the pelvis -> neck line
GAP_CLOSE = 0.03  # gaps narrower than 2 x this share of the height are closed for that test
SPINE_INSIDE = 0.95  # share of the straight pelvis-neck line that must lie in the outline
MAX_STANCE = 0.55  # a biped's feet stand closer together than this share of its height
TORSO_GROW = 1.15  # torso region: inscribed disks along the spine, grown by 15%
UPRIGHT_VIEW = 0.7  # |cos| between up and image +y above which a biped can be recognised


@dataclass(slots=True)
class _Graph:
    """Mutable working graph: node -> position, edges between axis points."""

    g: nx.Graph
    pos: dict[int, F64]
    next_id: int

    def add(self, p: F64) -> int:
        n = self.next_id
        self.next_id += 1
        self.pos[n] = np.asarray(p, np.float64)
        self.g.add_node(n)
        return n


def run(tri: Triangulation, sil: Silhouette, *, up_alignment: float,
        options: PipelineOptions) -> ChordalAxis:
    """Chordal axis of ``tri``, pruned and made into a tree, in image coordinates.

    ``up_alignment`` is |up . v|, the cosine between the mesh's up axis and the image's +y;
    the humanoid reasoning only runs when the figure is seen upright.
    """
    graph, terminals = _raw_axis(tri)
    before = _count_branches(graph.g)
    _teddy_prune(graph, tri, terminals)
    _prune_short(graph, options.prune_min_edges)
    boundary = sil.geometry.boundary
    _merge_close_junctions(graph, boundary)
    cuts = _break_cycles(graph, boundary)
    _prune_short(graph, options.prune_min_edges)
    roles: dict[int, str] = {}
    spine_nodes: set[int] = set()
    humanoid = _humanoid_frame(graph, sil) if up_alignment >= UPRIGHT_VIEW else None
    spine_line = None if humanoid is None else _spine_line(graph, sil, humanoid, tri.spacing)
    if humanoid is not None and spine_line is not None:
        roles, spine_nodes = _rebuild_torso(graph, sil, humanoid, spine_line)
    else:
        humanoid = None
    bridges = _connect_components(graph)
    if graph.g.number_of_edges() == 0:
        raise DegenerateSkeleton("the chordal axis is empty after pruning", stage=STAGE)
    diag: dict[str, Any] = {"humanoid": humanoid is not None, "cycles_cut": len(cuts),
                            "bridges": bridges}
    return _to_branches(graph, boundary, tri.spacing, roles, spine_nodes, before, diag, cuts)


# ----------------------------------------------------------------------------- raw axis


def _raw_axis(tri: Triangulation) -> tuple[_Graph, dict[int, int]]:
    """Point graph of the raw chordal axis and a map terminal node -> its triangle."""
    pts, tris, nbr = tri.points, tri.triangles, tri.neighbors
    graph = _Graph(nx.Graph(), {}, 0)
    edge_node: dict[tuple[int, int], int] = {}
    for t in range(len(tris)):
        for e in range(3):
            u = int(nbr[t, e])
            if u > t:
                a, b = int(tris[t, e]), int(tris[t, (e + 1) % 3])
                n = graph.add((pts[a] + pts[b]) / 2.0)
                graph.g.nodes[n]["edge"] = (a, b)
                edge_node[(t, u)] = edge_node[(u, t)] = n
    terminals: dict[int, int] = {}
    for t in range(len(tris)):
        mids = [edge_node[(t, int(u))] for u in nbr[t] if u >= 0]
        kind = int(tri.kinds[t])
        if kind == SLEEVE and len(mids) == 2:
            graph.g.add_edge(mids[0], mids[1])
        elif kind in (JUNCTION, TERMINAL):
            c = graph.add(pts[tris[t]].mean(axis=0))
            for m in mids:
                graph.g.add_edge(c, m)
            if kind == TERMINAL:
                terminals[c] = t
    return graph, terminals


def _count_branches(g: nx.Graph) -> int:
    """Number of maximal paths between nodes of degree other than 2."""
    return len(_chains(g))


def _chains(g: nx.Graph, extra: frozenset[int] = frozenset()) -> list[list[int]]:
    """Node paths between key nodes (degree != 2, or in ``extra``); cycles become closed chains."""
    key = {n for n in g.nodes if g.degree(n) != 2} | (extra & set(g.nodes))
    seen: set[frozenset[int]] = set()
    chains: list[list[int]] = []
    for k in sorted(key):
        for nb in sorted(g.neighbors(k)):
            if frozenset((k, nb)) in seen:
                continue
            path = [k, nb]
            seen.add(frozenset((k, nb)))
            while path[-1] not in key:
                nxt = [x for x in g.neighbors(path[-1]) if x != path[-2]]
                if not nxt:
                    break
                seen.add(frozenset((path[-1], nxt[0])))
                path.append(nxt[0])
                if path[-1] == path[0]:
                    break
            chains.append(path)
    for comp in nx.connected_components(g):
        if not comp & key and len(comp) > 2:
            cyc = [e[0] for e in nx.find_cycle(g.subgraph(comp))]
            chains.append([*cyc, cyc[0]])
    return chains


# ----------------------------------------------------------------------------- pruning


def _teddy_prune(graph: _Graph, tri: Triangulation, terminals: dict[int, int]) -> None:
    """Fan-prune each terminal region while its outline points fit the next edge's circle."""
    g, pts = graph.g, tri.points
    for term, t in terminals.items():
        if term not in g or g.degree(term) != 1:
            continue
        region = pts[tri.triangles[t]]
        path, prev, cur = [term], term, next(iter(g.neighbors(term)))
        bump = False  # the walk reached a junction with every point inside: a bump
        while True:
            a, b = g.nodes[cur].get("edge", (None, None))
            if a is None:
                bump = True
                break
            mid, r = (pts[a] + pts[b]) / 2.0, np.linalg.norm(pts[a] - pts[b]) / 2.0
            if np.max(np.linalg.norm(region - mid, axis=1)) > TEDDY_SLACK * r + 1e-12:
                break  # the fan ends here: ``cur`` becomes the leaf
            region = np.vstack([region, pts[[a, b]]])
            nxt = [x for x in g.neighbors(cur) if x != prev]
            if len(nxt) != 1:
                break
            path.append(cur)
            prev, cur = cur, nxt[0]
        if bump and g.degree(cur) < 3:
            continue  # the whole shape is one terminal region: keep it
        g.remove_nodes_from(path)


def _prune_short(graph: _Graph, min_edges: int) -> None:
    """Drop leaf chains with fewer than ``min_edges`` edges, repeatedly, never the last one."""
    g = graph.g
    changed = True
    while changed:
        changed = False
        chains = _chains(g)
        if len(chains) <= 1:
            return
        for ch in sorted(chains, key=len):
            if len(ch) - 1 >= min_edges:
                continue
            ends = (g.degree(ch[0]), g.degree(ch[-1]))
            if 1 not in ends or ends == (1, 1):
                continue
            leaf_first = ends[0] == 1
            inner = ch[:-1] if leaf_first else ch[1:]
            if all(n in g for n in inner):
                g.remove_nodes_from(inner)
                changed = True
                break


def _node_radius(graph: _Graph, nodes: list[int], boundary: object) -> F64:
    """Distance of each node to the outline."""
    p = np.array([graph.pos[n] for n in nodes], np.float64)
    return np.asarray(shapely.distance(shapely.points(p), boundary), np.float64)


def _merge_close_junctions(graph: _Graph, boundary: object) -> None:
    """Contract chains joining two junctions when shorter than the local radius."""
    g = graph.g
    changed = True
    while changed:
        changed = False
        for ch in _chains(g):
            if ch[0] == ch[-1] or g.degree(ch[0]) < 3 or g.degree(ch[-1]) < 3:
                continue
            p = np.array([graph.pos[n] for n in ch])
            length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            radius = float(_node_radius(graph, [ch[0], ch[-1]], boundary).max())
            if length < radius:
                keep = ch[0]
                graph.pos[keep] = p.mean(axis=0)
                for n in ch[1:]:
                    for nb in list(g.neighbors(n)):
                        if nb not in ch:
                            g.add_edge(keep, nb)
                    g.remove_node(n)
                changed = True
                break


def _break_cycles(graph: _Graph, boundary: object) -> list[tuple[int, int]]:
    """Cut every cycle at its narrowest node (holes such as arms on hips); return each cut's
    (node, twin) pair, the two new ends of the loop."""
    g = graph.g
    cuts: list[tuple[int, int]] = []
    while True:
        try:
            cycle = [e[0] for e in nx.find_cycle(g)]
        except nx.NetworkXNoCycle:
            return cuts
        interior = [n for n in cycle if g.degree(n) == 2] or cycle
        r = _node_radius(graph, interior, boundary)
        n = interior[int(np.argmin(r))]
        a, b = [x for x in g.neighbors(n) if x in cycle][:2]
        twin = graph.add(graph.pos[n])
        g.remove_edge(n, b)
        g.add_edge(twin, b)
        cuts.append((n, twin))


def _connect_components(graph: _Graph) -> int:
    """Join every separate axis piece (a limb split from the body by a gap in the outline)
    to the largest piece, at their closest nodes; return the number of bridges."""
    g, pos = graph.g, graph.pos
    comps = sorted((sorted(c) for c in nx.connected_components(g)), key=lambda c: (-len(c), c[0]))
    if len(comps) <= 1:
        return 0
    main = list(comps[0])
    for comp in comps[1:]:
        tree = cKDTree(np.array([pos[n] for n in main]))
        pts = np.array([pos[n] for n in comp])
        d, i = tree.query(pts)
        k = int(np.argmin(d))
        g.add_edge(comp[k], main[int(i[k])])
        main += comp
    return len(comps) - 1


# ----------------------------------------------------------------------------- humanoid


@dataclass(frozen=True, slots=True)
class _Humanoid:
    legs: tuple[int, int]
    head: int
    crotch: F64  # (2,)


def _leaf_chain(g: nx.Graph, leaf: int) -> list[int]:
    """Nodes from a leaf to the first node of degree other than 2 (included)."""
    path = [leaf]
    while True:
        nxt = [x for x in g.neighbors(path[-1]) if len(path) < 2 or x != path[-2]]
        if len(nxt) != 1 or len(path) > 1 and g.degree(path[-1]) != 2:
            return path
        path.append(nxt[0])


def _leaf_direction(g: nx.Graph, pos: dict[int, F64], leaf: int) -> F64:
    """Unit vector from a leaf's chain root to the leaf."""
    d = pos[leaf] - pos[_leaf_chain(g, leaf)[-1]]
    return np.asarray(d / max(float(np.linalg.norm(d)), 1e-12), np.float64)


def _humanoid_frame(graph: _Graph, sil: Silhouette) -> _Humanoid | None:
    """Find two legs with a crotch between them and a head above: a biped seen upright."""
    g, pos = graph.g, graph.pos
    leaves = sorted(n for n in g.nodes if g.degree(n) == 1)
    if len(leaves) < 3:
        return None
    minx, miny, maxx, maxy = sil.geometry.bounds
    h, w = maxy - miny, maxx - minx
    feet = [n for n in leaves if pos[n][1] < miny + FOOT_ZONE * h]
    if len(_distinct(feet, pos, 0.05 * w)) > 2:  # four feet on the ground: not a biped
        return None
    low = [n for n in leaves if pos[n][1] < miny + LEG_ZONE * h
           and _leaf_direction(g, pos, n)[1] < 0.0]
    low.sort(key=lambda n: pos[n][1])
    legs = _leg_pair(low, pos, w)
    if legs is None:
        return None
    lx = sorted((pos[legs[0]][0], pos[legs[1]][0]))
    if lx[1] - lx[0] > MAX_STANCE * h:  # feet this far apart are fore and hind legs
        return None
    crotch = _crotch(sil, lx, miny, maxy)
    if crotch is None:
        return None
    margin = max(0.25 * (lx[1] - lx[0]), 0.15 * w)
    heads = [n for n in leaves if n not in legs and pos[n][1] > maxy - LEG_ZONE * h
             and lx[0] - margin <= pos[n][0] <= lx[1] + margin
             and _leaf_direction(g, pos, n)[1] > 0.3]
    if not heads:
        return None
    head = max(heads, key=lambda n: pos[n][1])
    top = max(leaves, key=lambda n: pos[n][1])
    if top != head and pos[top][1] > pos[head][1] + 0.1 * h and not _is_raised_arm(pos, top, lx):
        return None
    if pos[head][1] < crotch[1] + 0.25 * h:
        return None
    centre = np.mean([pos[n] for n in _leaf_chain(g, head)], axis=0)  # a boxy head's leaf
    if abs(centre[0] - crotch[0]) > HEAD_LEAN * (centre[1] - crotch[1]):  # sits at a corner
        return None  # a head far forward of the hips: a camel or a horse, not a biped
    return _Humanoid(legs=legs, head=head, crotch=crotch)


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
            if abs(pos[a][0] - pos[b][0]) > 0.05 * width:
                return (a, b) if pos[a][0] < pos[b][0] else (b, a)
    return None


def _crotch(sil: Silhouette, legs_x: list[float], miny: float, maxy: float) -> F64 | None:
    """Top of the gap between the legs: the highest point of the empty region that opens
    downwards between the two feet (robust to a trunk or a tail hanging in between)."""
    h = maxy - miny
    box = shapely.box(legs_x[0], miny - 0.01 * h, legs_x[1], maxy)
    gap = box.difference(sil.geometry)
    parts = getattr(gap, "geoms", [gap])
    best: F64 | None = None
    for part in parts:
        if part.is_empty or part.bounds[1] > miny + 0.02 * h:
            continue
        xy = shapely.get_coordinates(part.exterior)
        ymax = float(xy[:, 1].max())
        flat = xy[xy[:, 1] >= ymax - 0.02 * h]  # a flat-topped gap: take its middle
        top = np.array([0.5 * (flat[:, 0].min() + flat[:, 0].max()), ymax])
        if top[1] > miny + 0.05 * h and (best is None or top[1] > best[1]):
            best = top
    return best


def _spine_line(graph: _Graph, sil: Silhouette, hm: _Humanoid, spacing: float) -> F64 | None:
    """Points from the pelvis (above the crotch) to the neck, or None when that line leaves
    the outline: a biped's spine runs inside its torso, a camel's belly-to-head line not."""
    pos = graph.pos
    boundary = sil.geometry.boundary
    leg_r = float(np.median(_node_radius(graph, list(hm.legs), boundary)))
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


def _rebuild_torso(graph: _Graph, sil: Silhouette, hm: _Humanoid,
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
        return int(round(0.75 * last))
    k = int(np.argmin(np.abs(spine[:, 1] - float(np.median(upper)))))
    return min(max(k, lo), hi)


def _entry(graph: _Graph, comp: list[int], cut: set[int], hm: _Humanoid, spine: F64) -> int:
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


def _attach_target(graph: _Graph, comp: set[int], entry: int, hm: _Humanoid, spine: list[int],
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


def _neck_point(graph: _Graph, head: int, boundary: object) -> F64:
    """Narrowest point of the head's chain below the head: the neck."""
    path = _leaf_chain(graph.g, head)
    if len(path) < 3:
        return np.asarray(graph.pos[path[-1]], np.float64)
    r = _node_radius(graph, path, boundary)
    k = len(path) // 4 + int(np.argmin(r[len(path) // 4:]))
    return np.asarray(graph.pos[path[k]], np.float64)


def _segment(a: F64, b: F64, spacing: float) -> F64:
    """Points from a to b about ``spacing`` apart (at least 4)."""
    k = max(4, int(np.ceil(np.linalg.norm(b - a) / max(spacing, 1e-12))) + 1)
    return np.asarray(a[None] + np.linspace(0.0, 1.0, k)[:, None] * (b - a)[None], np.float64)


def _drop_floating(graph: _Graph, keep: int) -> None:
    """Remove every node not connected to ``keep``."""
    comp = nx.node_connected_component(graph.g, keep)
    graph.g.remove_nodes_from([n for n in list(graph.g.nodes) if n not in comp])


# ----------------------------------------------------------------------------- output


def _to_branches(graph: _Graph, boundary: object, spacing: float, roles: dict[int, str],
                 spine_nodes: set[int], before: int, diag: dict[str, Any],
                 cuts: list[tuple[int, int]]) -> ChordalAxis:
    """Smooth, resample and package the tree's chains as branches between key nodes; a cut
    whose two ends both survive as key nodes becomes a loop."""
    g, pos = graph.g, graph.pos
    chains = _chains(g, frozenset(roles))
    keys = sorted({c[0] for c in chains} | {c[-1] for c in chains})
    index = {k: i for i, k in enumerate(keys)}
    branches, radii, ends, spine = [], [], [], []
    for ch in chains:
        p = np.array([pos[n] for n in ch], np.float64)
        p = _resample(_smooth(p), spacing)
        branches.append(frozen_array(p))
        radii.append(frozen_array(shapely.distance(shapely.points(p), boundary), np.float64))
        ends.append((index[ch[0]], index[ch[-1]]))
        spine.append(sum(n in spine_nodes for n in ch) > len(ch) // 2)
    nodes = np.array([pos[k] for k in keys], np.float64).reshape(-1, 2)
    degree = np.zeros(len(keys), np.int64)
    for a, b in ends:
        degree[a] += 1
        degree[b] += 1
    role = tuple(roles.get(k, "") for k in keys)
    loops = tuple((index[a], index[b]) for a, b in cuts if a in index and b in index)
    diag.update(leaves=int(np.sum(degree == 1)), junctions=int(np.sum(degree >= 3)))
    return ChordalAxis(
        nodes=frozen_array(nodes), node_degree=frozen_array(degree),
        branches=tuple(branches), branch_nodes=frozen_array(np.array(ends, np.int64).reshape(-1, 2)),
        branch_radius=tuple(radii), spine=frozen_array(np.array(spine, bool)),
        branches_before_pruning=before, diagnostics=diag, node_role=role, loops=loops,
    )


def _smooth(p: F64) -> F64:
    """Laplacian smoothing with fixed end points."""
    q = p.copy()
    for _ in range(SMOOTH_ITERATIONS):
        if len(q) > 2:
            q[1:-1] = 0.5 * q[1:-1] + 0.25 * (q[:-2] + q[2:])
    return q


def _resample(p: F64, spacing: float) -> F64:
    """Resample a polyline uniformly by arc length, keeping both ends."""
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.asarray(p[[0, -1]], np.float64)
    k = max(2, int(np.ceil(s[-1] / max(spacing, 1e-12))) + 1)
    t = np.linspace(0.0, s[-1], k)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)
