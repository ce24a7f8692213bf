"""Fingers apart in the mesh: a hand cut into cross-sections across its length.

Seen from the front, a T-posed hand's fingers lie side by side and the silhouette shows one
paddle; in 3D each finger has a surface of its own. Planes across the arm's line, from the
forearm to past the fingertips, cut the palm in one wide loop and, past the webs, each
finger in a narrow loop of its own (a hand made of separate shells, a robot's finger
segments, cuts the same way). A finger is the run of its loops from its tip back to where it
joins the rest; its joints sit on the loops' centres, which run along the finger's axis. The
thumb turns off the others' direction; the others are named from the front (where a T-posed
or lowered hand's thumb side is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from autoragdoll.pipeline.results import F64, I64, BoolA

SLICES = 64  # cuts from the start to the far end of the hand
PROBE_SHARE, PROBE_EVERY = 0.4, 3  # first, every third of the far 40% cuts: any fingers at all?
START = 0.44  # the cuts start this share of the forearm back from the wrist joint
REACH = 1.3  # the hand: mesh within this many hand lengths (wrist to the axis's tip) past that
WELD = 1e-4  # section end points closer than this many hand lengths are one point
MERGE = 0.1  # loops whose centres are closer than this many hand lengths are one section
STEP = 0.1  # a finger's loops on consecutive cuts: centres within this many hand lengths...
ALIKE = 1.7  # ...and sizes within this ratio
SKIP = 2  # a finger's track may miss this many cuts in a row
MIN_CUTS = 4  # a finger crosses at least this many cuts...
MIN_FINGER = 0.2  # ...and runs at least this share of the hand's length
RUN_SHARE = 0.5  # ...and at least this share of the longest finger's run (not a stray piece)
THUMB_RUN_SHARE = 0.4  # (a thumb: this share)
TIP_PAST = 0.3  # a finger's tip reaches past the others' first joints by this share of a finger
NARROW = 0.25  # a finger's loops: RMS radius at most this many hand lengths (not the palm's)
MIN_FINGERS, MAX_FINGERS = 3, 8  # fingers named; runs considered (stray pieces among them)
PROXIMAL_BACK = 0.2  # the first joint: this share of the finger's length back from the web
THUMB_ANGLE = 30.0  # degrees: a finger turned this far off the others' direction is the thumb
OUTWARD = 60.0  # degrees: a finger points out of the hand within this of the arm's line
NAMES = ("Index", "Middle", "Ring", "Little")


@dataclass(frozen=True, slots=True)
class Finger:
    """One finger found in the mesh.

    kind : "Thumb", "Index", "Middle", "Ring" or "Little"
    joints : (4, 3) float64, first (the thumb's metacarpal, else proximal), second, third
        joint and the tip
    """

    kind: str
    joints: F64


@dataclass(frozen=True, slots=True)
class _Section:
    """One loop (or merged loops) of one cut: the cut's index, its centre and its points."""

    cut: int
    centre: F64  # (3,)
    points: F64  # (p, 3) the loop's segments' midpoints

    @property
    def size(self) -> float:
        """RMS distance of the loop's points from its centre."""
        return max(float(np.sqrt(((self.points - self.centre) ** 2).sum(axis=1).mean())), 1e-300)


def find(vertices: F64, faces: I64, hand: F64, forearm: F64, tip: F64, forward: F64,
         phalanges: tuple[float, float]) -> tuple[Finger, ...]:
    """The fingers of the hand whose wrist joint is ``hand`` (the arm runs from ``forearm``;
    ``tip`` is where its axis ends), or () when the mesh does not part at least
    ``MIN_FINGERS`` of them. ``phalanges``: the second and third joints' shares of a finger's
    length from its first joint."""
    length = float(np.linalg.norm(tip - hand))
    axis = hand - forearm
    norm = float(np.linalg.norm(axis))
    if length <= 0.0 or norm <= 0.0 or len(faces) == 0:
        return ()
    axis = axis / norm
    start = hand - START * (hand - forearm)  # from the forearm: the wrist may sit past the palm
    sections = _sections(vertices, faces, start, axis, length, REACH * length + START * norm)
    if not sections:
        return ()
    chains = _chains(sections, length)
    if not MIN_FINGERS <= len(chains) <= MAX_FINGERS:
        return ()
    joints = [_joints([sections[k].centre for k in c], phalanges) for c in chains]
    parting = [float((sections[c[0]].centre - start) @ axis) for c in chains]
    return _named(joints, parting, forward, axis)


def _sections(vertices: F64, faces: I64, start: F64, axis: F64, length: float, radius: float
              ) -> list[_Section]:
    """The loops of cuts across ``axis`` from ``start`` to the far end of the mesh within
    ``radius`` of it (``length``: the hand's, which the tolerances scale with)."""
    rel = vertices - start
    along = rel @ axis
    near = (np.einsum("ij,ij->i", rel, rel) <= radius * radius) & (along >= 0.0)
    if not near.any():
        return []
    reach = float(along[near].max())
    heights = np.linspace(0.0, reach, SLICES + 2)[1:-1]
    probe = heights[-int(PROBE_SHARE * len(heights))::PROBE_EVERY]
    if len(probe) == 0:
        return []
    far = _part(vertices, faces, near & (along >= probe[0]))
    cut = _loops(far, start, axis, probe, length)[0] if far is not None else np.zeros(0, int)
    hand = _part(vertices, faces, near)
    if hand is None or len(cut) == 0 or np.bincount(cut).max() < MIN_FINGERS:
        return []  # the hand's far part never cuts into three loops: no fingers apart
    cut, centre, seg_cut_loop, mid = _loops(hand, start, axis, heights, length)
    inside = np.linalg.norm(centre - start, axis=1) <= radius
    order = np.argsort(seg_cut_loop, kind="stable")
    bounds = np.searchsorted(seg_cut_loop[order], np.arange(len(cut) + 1))
    return [_Section(int(cut[g]), centre[g], mid[order[bounds[g]:bounds[g + 1]]])
            for g in np.flatnonzero(inside)]


def _part(vertices: F64, faces: I64, near: BoolA) -> trimesh.Trimesh | None:
    """The faces touching a ``near`` vertex, as a mesh of their own vertices (None: none)."""
    touch = faces[near[faces[:, 0]] | near[faces[:, 1]] | near[faces[:, 2]]]  # any corner
    if len(touch) == 0:
        return None
    used, local = np.unique(touch, return_inverse=True)
    return trimesh.Trimesh(vertices[used], local.reshape(-1, 3), process=False)


def _loops(part: trimesh.Trimesh, start: F64, axis: F64, heights: F64, length: float
           ) -> tuple[I64, F64, I64, F64]:
    """The loops of every cut: the closed (or open) curves its segments form, welded at
    shared end points, nearby ones (nested shells, two walls of one finger) merged. Returns
    each loop's cut (g,), length-weighted centre (g, 3), each segment's loop (s,) and
    midpoint (s, 3)."""
    lines, to_3d, _ = trimesh.intersections.mesh_multiplane(part, start, axis, heights)
    counts = np.array([len(x) for x in lines], np.int64)
    if counts.sum() == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3))
    seg_cut = np.repeat(np.arange(len(lines)), counts)
    flat = np.concatenate([np.asarray(x, np.float64).reshape(-1, 2) for x in lines if len(x)])
    m = np.asarray(to_3d, np.float64)[np.repeat(seg_cut, 2)]
    ends = np.einsum("nij,nj->ni", m[:, :3, :2], flat) + m[:, :3, 3]
    cell = np.round(ends / (WELD * length)).astype(np.int64)
    cell -= cell.min(axis=0)
    span = cell.max(axis=0) + 1
    key = ((np.repeat(seg_cut, 2) * span[0] + cell[:, 0]) * span[1] + cell[:, 1]) * span[2] \
        + cell[:, 2]
    _, point = np.unique(key, return_inverse=True)
    point = point.reshape(-1, 2)  # each segment's two end points' ids
    n_points = int(point.max()) + 1
    seg_label = _components(point, n_points)[point[:, 0]]
    closed = _closed(point, seg_label, n_points)
    if not closed.any():
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3))
    keep = closed[seg_label]  # a loop with a loose end is a sheet (hair, cloth) or debris
    point, seg_cut = point[keep], seg_cut[keep]
    _, seg_label = np.unique(seg_label[keep], return_inverse=True)
    ends = ends.reshape(-1, 2, 3)[keep]
    w = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1) + 1e-300
    mid = ends.mean(axis=1)
    count = int(seg_label.max()) + 1
    total = np.bincount(seg_label, w, count)
    centres = np.stack([np.bincount(seg_label, w * mid[:, k], count) for k in range(3)],
                       axis=1) / total[:, None]
    loop_cut = np.zeros(count, np.int64)
    loop_cut[seg_label] = seg_cut
    pairs = _close_pairs(centres, loop_cut, MERGE * length)
    group = _components(pairs, count)
    gt = np.bincount(group, total)
    merged = np.stack([np.bincount(group, total * centres[:, k]) for k in range(3)],
                      axis=1) / gt[:, None]
    g_cut = np.zeros(len(merged), np.int64)
    g_cut[group] = loop_cut
    return g_cut, merged, group[seg_label], mid


def _closed(point: I64, seg_label: I64, n_points: int) -> BoolA:
    """(loops,) whether each loop closes: no end point of its segments is a loose end (one
    segment's only; a cut through a vertex may join more than two), and it has three
    segments or more."""
    degree = np.bincount(point.ravel(), minlength=n_points)
    loops = int(seg_label.max()) + 1
    loose = np.bincount(seg_label, (degree[point] == 1).any(axis=1), loops) > 0
    return ~loose & (np.bincount(seg_label, minlength=loops) >= 3)


def _components(pairs: I64, n: int) -> I64:
    """(n,) connected-component label of each of ``n`` nodes linked by ``pairs`` (p, 2)."""
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return np.asarray(connected_components(graph, directed=False)[1], np.int64)


def _close_pairs(centres: F64, cut: I64, tol: float) -> I64:
    """(p, 2) pairs of loops of the same cut whose centres are within ``tol``."""
    order = np.argsort(cut, kind="stable")
    bounds = np.searchsorted(cut[order], np.arange(int(cut.max()) + 2))
    out = [np.zeros((0, 2), np.int64)]
    for c in range(len(bounds) - 1):
        idx = order[bounds[c]:bounds[c + 1]]
        if len(idx) > 1:
            d = np.linalg.norm(centres[idx, None] - centres[None, idx], axis=2)
            i, j = np.nonzero(np.triu(d <= tol, 1))
            out.append(np.stack([idx[i], idx[j]], axis=1))
    return np.concatenate(out)


def _chains(sections: list[_Section], length: float) -> list[list[int]]:
    """Each finger's sections (indices) from where it parts from the rest to its tip.

    Tracks run from the fingertips towards the wrist, cut by cut: each continues into the
    nearest loop of the next cut whose centre is within ``STEP`` hand lengths and whose size
    is alike (a palm's wide loop does not continue a finger's narrow one; two fingers do not
    share a loop), over at most ``SKIP`` cuts that miss it (a gap between a robot finger's
    segments); sizes compare with the track's median. A finger is a narrow track (``NARROW``)
    that stops before the first cut (the forearm's), crosses ``MIN_CUTS`` cuts and runs
    ``MIN_FINGER`` of the hand's length and ``RUN_SHARE`` of the longest such run."""
    if not sections:
        return []
    by_cut: dict[int, list[int]] = {}
    for i, x in enumerate(sections):
        by_cut.setdefault(x.cut, []).append(i)
    size = [x.size for x in sections]
    tracks: list[list[int]] = []
    misses: list[int] = []
    for c in range(max(by_cut), -1, -1):
        here = by_cut.get(c, [])
        live = [t for t in range(len(tracks)) if misses[t] <= SKIP]
        usual = {t: float(np.median([size[k] for k in tracks[t]])) for t in live}
        wants = sorted(
            (float(np.linalg.norm(sections[i].centre - sections[tracks[t][-1]].centre)), t, i)
            for t in live for i in here
            if max(size[i], usual[t]) <= ALIKE * min(size[i], usual[t]))
        taken_t: set[int] = set()
        taken_i: set[int] = set()
        for gap, t, i in wants:
            if gap <= STEP * length and t not in taken_t and i not in taken_i:
                tracks[t].append(i)
                misses[t] = 0
                taken_t.add(t)
                taken_i.add(i)
        for t in live:
            if t not in taken_t:
                misses[t] += 1
        for i in here:
            if i not in taken_i:
                tracks.append([i])
                misses.append(0)
    runs = []
    for track in tracks:
        chain = track[::-1]
        cuts = {sections[k].cut for k in chain}
        run = float(np.linalg.norm(sections[chain[-1]].centre - sections[chain[0]].centre))
        thin = float(np.median([size[k] for k in chain])) <= NARROW * length
        if thin and min(cuts) > 0 and len(cuts) >= MIN_CUTS and run >= MIN_FINGER * length:
            runs.append((run, chain))
    longest = max((r for r, _ in runs), default=0.0)
    return [chain for r, chain in runs if r >= THUMB_RUN_SHARE * longest]


def _joints(centres: list[F64], phalanges: tuple[float, float]) -> F64:
    """(4, 3) a finger's joints on the polyline of its loops' centres: the first one
    ``PROXIMAL_BACK`` of its length back from the web (the knuckle lies under it), then the
    phalanges' shares of the way from there to the tip, and the tip."""
    line = np.array(centres, np.float64)
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    total = float(seg.sum())
    start = line[0] - PROXIMAL_BACK * total * (line[1] - line[0]) / max(float(seg[0]), 1e-300)
    line = np.vstack([start, line])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    at = [np.array([np.interp(s * arc[-1], arc, line[:, k]) for k in range(3)])
          for s in phalanges]
    return np.array([line[0], *at, line[-1]], np.float64)


def _named(joints: list[F64], parting: list[float], forward: F64, axis: F64
           ) -> tuple[Finger, ...]:
    """Fingers named, of the runs pointing out of the hand (within ``OUTWARD`` of the arm's
    line): the thumb, when one turns ``THUMB_ANGLE`` or more off the others'
    mean direction (the nearest the wrist of such), then index to little from the front
    (where a T-posed or lowered hand's thumb side is); a finger runs ``RUN_SHARE`` of the
    longest (a thumb ``THUMB_RUN_SHARE``), and a run whose tip does not reach ``TIP_PAST`` of
    a finger past the others' first joints is a piece of the palm, not a finger."""
    keep = [i for i, j in enumerate(joints)
            if float(_unit(j[-1] - j[0]) @ axis) >= np.cos(np.deg2rad(OUTWARD))]
    joints, parting = [joints[i] for i in keep], [parting[i] for i in keep]
    if len(joints) < MIN_FINGERS:
        return ()
    heading = [_unit(j[-1] - j[0]) for j in joints]
    thumb = None
    for i in sorted(range(len(joints)), key=lambda k: parting[k]):
        others = [heading[k] for k in range(len(joints)) if k != i]
        if others and float(heading[i] @ _unit(np.sum(others, axis=0))) <= np.cos(
                np.deg2rad(THUMB_ANGLE)):
            thumb = i
            break
    run = [float(np.linalg.norm(j[-1] - j[0])) for j in joints]
    rest = [i for i in range(len(joints)) if i != thumb and run[i] >= RUN_SHARE * max(run)]
    if len(rest) < 2:
        return ()
    first = float(np.median([joints[i][0] @ axis for i in rest]))
    past = TIP_PAST * float(np.median([run[i] for i in rest]))
    rest = [i for i in rest if float(joints[i][-1] @ axis) >= first + past]
    rest = sorted(sorted(rest, key=lambda i: -float(np.linalg.norm(joints[i][-1] - joints[i][0])))
                  [:len(NAMES)], key=lambda i: -float(joints[i][0] @ forward))
    out = [Finger("Thumb", joints[thumb])] if thumb is not None else []
    out += [Finger(name, joints[i]) for name, i in zip(NAMES, rest, strict=False)]
    return tuple(out) if len(out) >= MIN_FINGERS else ()


def _unit(v: F64) -> F64:
    return np.asarray(v / max(float(np.linalg.norm(v)), 1e-300), np.float64)
