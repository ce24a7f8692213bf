"""The chordal axis as a mutable working graph, shared by the axis stage and the biped rebuild."""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np
import shapely

from autoragdoll.pipeline.results import F64


@dataclass(slots=True)
class AxisGraph:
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


def chains(g: nx.Graph, extra: frozenset[int] = frozenset()) -> list[list[int]]:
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


def node_radius(graph: AxisGraph, nodes: list[int], boundary: object) -> F64:
    """Distance of each node to the outline."""
    p = np.array([graph.pos[n] for n in nodes], np.float64)
    return np.asarray(shapely.distance(shapely.points(p), boundary), np.float64)




def leaf_chain(g: nx.Graph, leaf: int) -> list[int]:
    """Nodes from a leaf to the first node of degree other than 2 (included)."""
    path = [leaf]
    while True:
        nxt = [x for x in g.neighbors(path[-1]) if len(path) < 2 or x != path[-2]]
        if len(nxt) != 1 or len(path) > 1 and g.degree(path[-1]) != 2:
            return path
        path.append(nxt[0])
