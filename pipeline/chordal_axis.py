"""Chordal axis of the triangulated outline: pruned, acyclic, with a spine for humanoids.

The raw axis joins the midpoints of interior edges through sleeve triangles and meets at
junction-triangle centroids (Pan et al. 2009, after Igarashi et al. 1999). Terminal regions
are fan-pruned as in Teddy, short leaf axes are dropped (the 2014 report's rule), nearby
junctions are merged, cycles are cut at their narrowest point, and a humanoid's torso is
rebuilt from legs, crotch, pelvis and neck (:mod:`autoragdoll.pipeline.biped`) so that it
always gets a spine.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import networkx as nx
import numpy as np
import shapely
from scipy.spatial import cKDTree

from autoragdoll.pipeline import biped
from autoragdoll.pipeline.axis_graph import AxisGraph, chains, node_radius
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
# A leaf branch of a non-biped survives only if at least this many times as long as the body
# is wide (2 x the largest inscribed radius at and just beside the junction) where it joins:
# outline noise, the corners of square parts and seams between rigid parts are shorter.
JOIN_WIDTHS = 1.0
# A biped's sideways leaf chain is a limb only if, from some share of the way out
# (ACROSS_SHARES), the rest of it is longer than this many times the body's reach beside it.
INNER_REACH = 1.0
ACROSS_SHARES = (0.5, 0.6, 0.7, 0.8, 0.9)
SMOOTH_ITERATIONS = 4
# A leaf end of a shape seen upright (|up . v| >= STANDING_VIEW) within GROUND_SHARE of the
# outline's height from its bottom, reached within STANDING_ANGLE degrees of straight down,
# stands on the ground: a leg, kept however short.
STANDING_VIEW = 0.9
GROUND_SHARE = 0.05
STANDING_ANGLE = 35.0
# A loop's side under this share of its other side's median width is a strap along a limb.
STRAP_RATIO = 0.35


def run(tri: Triangulation, sil: Silhouette, *, up_alignment: float,
        options: PipelineOptions, find_torso: bool = True) -> ChordalAxis:
    """Chordal axis of ``tri``, pruned and made into a tree, in image coordinates.

    ``up_alignment`` is |up . v|, the cosine between the mesh's up axis and the image's +y;
    the humanoid reasoning only runs when the figure is seen upright, and only when ``find_torso``.
    """
    graph, terminals = _raw_axis(tri)
    before = _count_branches(graph.g)
    _teddy_prune(graph, tri, terminals)
    _prune_short(graph, options.prune_min_edges)
    boundary = sil.geometry.boundary
    _merge_close_junctions(graph, boundary)
    cuts = _break_cycles(graph, boundary)
    _prune_short(graph, options.prune_min_edges)
    torso = (biped.rebuild(graph, sil, up_alignment=up_alignment, spacing=tri.spacing)
             if find_torso else None)
    roles, spine_nodes = (torso.roles, torso.spine_nodes) if torso else ({}, set())
    ground = _ground_line(sil) if up_alignment >= STANDING_VIEW else None
    narrow = (_prune_inner_growths(graph, sil.geometry, _torso_nodes(roles), spine_nodes)
              if torso else _prune_narrow_joins(graph, boundary,
                                                frozenset(n for cut in cuts for n in cut), ground))
    bridges = _connect_components(graph)
    if graph.g.number_of_edges() == 0:
        raise DegenerateSkeleton("the chordal axis is empty after pruning", stage=STAGE)
    diag: dict[str, Any] = {"humanoid": torso is not None, "cycles_cut": len(cuts),
                            "bridges": bridges, "short_branches_pruned": narrow,
                            "humanoid_firm": torso is not None and torso.firm}
    return _to_branches(graph, boundary, tri.spacing, roles, spine_nodes, before, diag, cuts)


# ----------------------------------------------------------------------------- raw axis


def _raw_axis(tri: Triangulation) -> tuple[AxisGraph, dict[int, int]]:
    """Point graph of the raw chordal axis and a map terminal node -> its triangle."""
    pts, tris, nbr = tri.points, tri.triangles, tri.neighbors
    graph = AxisGraph(nx.Graph(), {}, 0)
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
    return len(chains(g))


# ----------------------------------------------------------------------------- pruning


def _teddy_prune(graph: AxisGraph, tri: Triangulation, terminals: dict[int, int]) -> None:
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


def _prune_short(graph: AxisGraph, min_edges: int) -> None:
    """Drop leaf chains with fewer than ``min_edges`` edges, repeatedly, never the last one."""
    g = graph.g
    changed = True
    while changed:
        changed = False
        paths = chains(g)
        if len(paths) <= 1:
            return
        for ch in sorted(paths, key=len):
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


def _ground_line(sil: Silhouette) -> float:
    """Image height under which a leaf end stands on the ground (the outline seen upright)."""
    _, low, _, high = (float(x) for x in sil.geometry.bounds)
    return low + GROUND_SHARE * (high - low)


def _standing(p: F64, ground: float | None) -> bool:
    """True for a leaf chain (leaf first) that reaches the ground from above, within
    STANDING_ANGLE of straight down: a leg, however short beside the body (a pig's)."""
    if ground is None or float(p[0, 1]) > ground:
        return False
    d = p[0] - p[-1]
    return bool(-d[1] >= np.cos(np.deg2rad(STANDING_ANGLE)) * float(np.linalg.norm(d)))


def _prune_narrow_joins(graph: AxisGraph, boundary: object,
                        loop_ends: frozenset[int] = frozenset(),
                        ground: float | None = None) -> int:
    """Drop leaf chains shorter than JOIN_WIDTHS x the body's width at their junction,
    shortest first, while more than two leaves remain; return how many were dropped. A
    chain ending at a cut cycle's end (``loop_ends``: half a handle) is kept, and so is one
    standing on the ground (:func:`_standing`; ``ground`` is None unless seen upright); the
    width at a trunk's end forked in two is measured just beside the fork (:func:`_join_width`)."""
    g, pos = graph.g, graph.pos
    dropped = 0
    while sum(1 for n in g.nodes if g.degree(n) == 1) > 2:
        best: tuple[float, list[int]] | None = None
        leaves = []
        for ch in chains(g):
            ends = (g.degree(ch[0]), g.degree(ch[-1]))
            if sorted(ends)[0] != 1 or max(ends) < 3:
                continue
            leaf_first = ends[0] == 1
            if (ch[0] if leaf_first else ch[-1]) in loop_ends:
                continue
            leaves.append(ch if leaf_first else ch[::-1])
        forks = Counter(ch[-1] for ch in leaves)
        for ch in leaves:
            junction = ch[-1]
            p = np.array([pos[n] for n in ch])
            length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            if forks[junction] >= 2 and g.degree(junction) == 3:  # a trunk's end forked in two
                width = _join_width(graph, junction, set(ch) - {junction}, boundary)
            else:
                width = 2.0 * float(node_radius(graph, [junction], boundary)[0])
            if _standing(p, ground):
                continue
            if length < JOIN_WIDTHS * width and (best is None or length / width < best[0]):
                best = (length / width, ch[:-1])
        if best is None:
            return dropped
        g.remove_nodes_from(best[1])
        dropped += 1
    return dropped


def _join_width(graph: AxisGraph, junction: int, leaf: set[int], boundary: object) -> float:
    """The body's width where a trunk's end forks into two leaf chains: twice the largest
    distance to the outline at the junction or on the rest of the axis within that distance
    of it. A fork into a rounded end's two corners sits near the end, where the outline is
    close on three sides, and its own distance would take the body for half as wide as it
    is (a capsule seen a degree off its best view then kept both corners as limbs)."""
    g, pos = graph.g, graph.pos
    reach = float(node_radius(graph, [junction], boundary)[0])
    near, seen, frontier = [junction], {junction}, [(junction, 0.0)]
    while frontier:
        node, walked = frontier.pop()
        for nxt in g.neighbors(node):
            if nxt in seen or nxt in leaf:
                continue
            step = walked + float(np.linalg.norm(np.asarray(pos[nxt]) - np.asarray(pos[node])))
            if step <= reach:
                seen.add(nxt)
                near.append(nxt)
                frontier.append((nxt, step))
    return 2.0 * float(node_radius(graph, near, boundary).max())


def _prune_inner_growths(graph: AxisGraph, outline: Any, torso: set[int], spine: set[int]) -> int:
    """Drop a biped's sideways leaf chains from the spine that do not stand out of the body
    (:func:`_stands_out`), as along a skirt's hem, whose axis runs out to the hem's corner
    with the dress above it. Chains running more up and down than sideways (the image is
    upright: arms held down beside the torso, a tail), chains from elsewhere (fingers from a
    hand) and chains holding a ``torso`` role or ``spine`` node are kept; return how many
    were dropped."""
    keep = torso | spine
    g, pos = graph.g, graph.pos
    dropped = 0
    while True:
        for ch in chains(g):
            ends = (g.degree(ch[0]), g.degree(ch[-1]))
            if sorted(ends)[0] != 1 or max(ends) < 3:
                continue
            growth = ch[:-1] if ends[0] == 1 else ch[1:]
            if keep & set(growth) or (ch[-1] if ends[0] == 1 else ch[0]) not in spine:
                continue
            p = np.array([pos[n] for n in (ch if ends[0] != 1 else ch[::-1])])  # junction first
            run, rise = np.abs(p[-1] - p[0])
            if rise < run and not _stands_out(outline, p):
                g.remove_nodes_from(growth)
                dropped += 1
                break
        else:
            return dropped


def _torso_nodes(roles: dict[int, str]) -> set[int]:
    """Nodes of the torso's own roles (pelvis, chest, neck, head, feet; not the limbs' roots)."""
    return {n for n, r in roles.items() if r != "limb_root"}


def _stands_out(outline: Any, p: F64) -> bool:
    """Whether polyline ``p`` (k, 2), junction first, runs out of the body as a limb: at some
    share of the way out (ACROSS_SHARES), the rest of it is longer than INNER_REACH times the
    body's reach beside it there (the farther distance to the outline perpendicular to the
    chord; a limb is narrow on both sides, a hem's corner has the dress on one)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    chord = p[-1] - p[0]
    norm = float(np.linalg.norm(chord))
    if norm <= 0.0 or arc[-1] <= 0.0:
        return True
    normal = np.array([-chord[1], chord[0]]) / norm
    minx, miny, maxx, maxy = outline.bounds
    far = 2.0 * float(np.hypot(maxx - minx, maxy - miny))
    for share in ACROSS_SHARES:
        at = np.array([np.interp(share * arc[-1], arc, p[:, k]) for k in range(2)])
        sides = []
        for sign in (1.0, -1.0):
            hit = shapely.LineString([at, at + sign * far * normal]).intersection(outline.boundary)
            sides.append(float(shapely.Point(at).distance(hit)) if not hit.is_empty else np.inf)
        if (1.0 - share) * float(arc[-1]) > INNER_REACH * max(sides):
            return True
    return False


def _merge_close_junctions(graph: AxisGraph, boundary: object) -> None:
    """Contract chains joining two junctions when shorter than the local radius."""
    g = graph.g
    changed = True
    while changed:
        changed = False
        for ch in chains(g):
            if ch[0] == ch[-1] or g.degree(ch[0]) < 3 or g.degree(ch[-1]) < 3:
                continue
            p = np.array([graph.pos[n] for n in ch])
            length = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            radius = float(node_radius(graph, [ch[0], ch[-1]], boundary).max())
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


def _break_cycles(graph: AxisGraph, boundary: object) -> list[tuple[int, int]]:
    """Cut every cycle at its narrowest node (holes such as arms on hips); return each cut's
    (node, twin) pair, the two new ends of the loop."""
    g = graph.g
    cuts: list[tuple[int, int]] = []
    while True:
        try:
            cycle = [e[0] for e in nx.find_cycle(g)]
        except nx.NetworkXNoCycle:
            return cuts
        if _drop_strap(graph, cycle, boundary):
            continue
        interior = [n for n in cycle if g.degree(n) == 2] or cycle
        r = node_radius(graph, interior, boundary)
        n = interior[int(np.argmin(r))]
        a, b = [x for x in g.neighbors(n) if x in cycle][:2]
        twin = graph.add(graph.pos[n])
        g.remove_edge(n, b)
        g.add_edge(twin, b)
        cuts.append((n, twin))


def _drop_strap(graph: AxisGraph, cycle: list[int], boundary: object) -> bool:
    """Remove the thin side of a loop joined to the rest at two nodes, when its median width
    is under STRAP_RATIO of the other side's: a strap or a flap lying along a limb, parted
    from it by a slit in the outline, is no second limb and no handle. True if removed."""
    g = graph.g
    joins = [i for i, n in enumerate(cycle) if g.degree(n) > 2]
    if len(joins) != 2:
        return False
    i, j = joins
    sides = [cycle[i + 1:j], cycle[j + 1:] + cycle[:i]]
    if not all(sides):
        return False
    width = [float(np.median(node_radius(graph, side, boundary))) for side in sides]
    thin = int(np.argmin(width))
    if width[thin] >= STRAP_RATIO * width[1 - thin]:
        return False
    g.remove_nodes_from(sides[thin])
    return True


def _connect_components(graph: AxisGraph) -> int:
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


# ----------------------------------------------------------------------------- output


def _to_branches(graph: AxisGraph, boundary: object, spacing: float, roles: dict[int, str],
                 spine_nodes: set[int], before: int, diag: dict[str, Any],
                 cuts: list[tuple[int, int]]) -> ChordalAxis:
    """Smooth, resample and package the tree's chains as branches between key nodes; a cut
    whose two ends both survive as key nodes becomes a loop."""
    g, pos = graph.g, graph.pos
    paths = chains(g, frozenset(roles))
    keys = sorted({c[0] for c in paths} | {c[-1] for c in paths})
    index = {k: i for i, k in enumerate(keys)}
    branches, radii, ends, spine = [], [], [], []
    for ch in paths:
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
