"""Separate: shrink non-adjacent bodies apart, then regrow them over the mesh left bare.

Of each offending pair the body whose cut uncovers fewer vertices is cut, until they are
separated; two overlapping bodies whose separation would strip much of the mesh between
them are welded (a fixed constraint) instead.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from autoragdoll.pipeline.ragdoll.fit import (
    SEPARATION_GAP,
    SHRINK_STEP,
    Fit,
    apart,
    grow,
    near_pairs,
    overlap,
    overlaps,
)
from autoragdoll.pipeline.ragdoll.measure import COVERAGE_GROW
from autoragdoll.pipeline.ragdoll.shapes import EPS, vector_norm, within_ball, within_level
from autoragdoll.pipeline.results import F64, I64, LoopConstraint, Mesh, frozen_array

# Adjacent bodies may overlap near the joint (their collisions are off), but at most this share
# of the smaller one (a body more inside its neighbour than ADJACENT_SWALLOW is merged).
ADJACENT_OVERLAP_LIMIT = 0.9
# Ways to cut a body (see _cut); separation makes whichever uncovers fewest points.
CUT_MODES = ("mixed", "axial", "radial")
MAX_SHRINK_ROUNDS = 200
# Regrowth (see _regrow) runs at most this many rounds.
MAX_REGROW_ROUNDS = 40
# Welding (see separate_or_weld): a pair is fused when separating it would leave more than
# this share of the rigged vertices uncovered between the two; at most MAX_WELDS welds.
WELD_UNCOVERED_SHARE = 0.01
MAX_WELDS = 4
# Vertices whose coverage the separation step protects (larger meshes are subsampled).
MAX_COVER_POINTS = 6000
# A cut's candidate cover points lie within a ball grown by this share beyond every trial
# body's grown reach (far above the rounding of the distances; see _near_cover).
NEAR_SLACK = 1e-6


def separate_or_weld(fitted: list[Fit], edges: set[tuple[int, int]], cover: F64
                      ) -> tuple[list[Fit], int, tuple[LoopConstraint, ...]]:
    """Separate the fitted bodies (then regrow them), welding fused pairs instead.

    Two non-adjacent bodies that overlap as fitted, and whose separation leaves more than
    WELD_UNCOVERED_SHARE of the cover points uncovered between them, are one rigid piece
    the skeleton cannot see as a loop (a cup wall's front and back halves, split from one
    silhouette branch, meet at its sides): they get a fixed constraint, which makes them
    adjacent (``edges`` grows), and separation starts again. Returns the separated bodies,
    the shrink rounds of the last pass and the welds.
    """
    welds: list[LoopConstraint] = []
    while True:
        fits = [f.copy() for f in fitted]
        rounds = _separate(fits, edges, cover)
        _regrow(fits, edges, cover)
        weld = _fused_pair(fitted, fits, edges, cover) if len(welds) < MAX_WELDS else None
        if weld is None:
            return fits, rounds, tuple(welds)
        welds.append(weld)
        edges.add((weld.body1, weld.body2))


def _fused_pair(fitted: list[Fit], fits: list[Fit], edges: set[tuple[int, int]],
                cover: F64) -> LoopConstraint | None:
    """The weld of the non-adjacent pair, overlapping as ``fitted``, with most uncovered
    cover points between their separated ``fits`` (a point lies between the two bodies of
    least shape level); None when no pair has more than WELD_UNCOVERED_SHARE of them."""
    if len(fits) < 2:
        return None
    levels = np.array([f.level(cover) for f in fits])
    miss = np.flatnonzero((levels > 1.0 + COVERAGE_GROW).all(axis=0))
    if len(miss) <= WELD_UNCOVERED_SHARE * len(cover):
        return None
    two = np.sort(np.argsort(levels[:, miss], axis=0)[:2], axis=0)
    adjacent = {(min(a, b), max(a, b)) for a, b in edges}
    pairs, count = np.unique(two.T, axis=0, return_counts=True)
    for k in np.argsort(-count, kind="stable"):
        a, b = int(pairs[k, 0]), int(pairs[k, 1])
        if count[k] <= WELD_UNCOVERED_SHARE * len(cover):
            return None
        if (a, b) in adjacent or apart(fitted[a], fitted[b]):
            continue
        between = cover[miss[(two[0] == a) & (two[1] == b)]]
        return LoopConstraint(body1=a, body2=b, pivot=frozen_array(between.mean(axis=0)),
                              kind="fixed")
    return None


def _separate(fits: list[Fit], edges: set[tuple[int, int]], cover: F64) -> int:
    """Shrink bodies until non-adjacent ones are apart and adjacent ones overlap little.

    Of each offending pair, the body whose cut uncovers fewer of the ``cover`` points (those
    no other body holds) is cut; the smaller one on a tie.
    """
    adjacent = {(min(a, b), max(a, b)) for a, b in edges}
    held = np.array([f.level(cover) <= 1.0 + COVERAGE_GROW for f in fits])
    seen: dict[tuple[bytes, bytes], bool] = {}  # apart() of pairs of body states tested
    shares: dict[tuple[bytes, bytes], float] = {}  # overlap() of pairs of body states measured

    def is_apart(a: Fit, b: Fit) -> bool:
        key = (_state(a), _state(b))
        if key not in seen:
            seen[key] = apart(a, b)
        return seen[key]

    def overlap_shares(jointed: list[tuple[int, int]]) -> dict[tuple[int, int], float]:
        keys = [(_state(fits[a]), _state(fits[b])) for a, b in jointed]
        todo = {k: p for k, p in zip(keys, jointed, strict=True) if k not in shares}
        found = overlaps([(fits[a], fits[b]) for a, b in todo.values()])
        shares.update(zip(todo, found, strict=True))
        return {p: shares[k] for p, k in zip(jointed, keys, strict=True)}

    for rounds in range(MAX_SHRINK_ROUNDS):
        pairs = near_pairs(fits)
        share = overlap_shares([(a, b) for a, b in pairs if (a, b) in adjacent])
        offenders = [
            (a, b) for a, b in pairs
            if (share[a, b] > ADJACENT_OVERLAP_LIMIT
                if (a, b) in adjacent else not is_apart(fits[a], fits[b]))
        ]
        if not offenders:
            return rounds
        moved = False
        for a, b in offenders:
            moved |= _shrink_pair(fits, a, b, cover, held)
        if not moved:
            return rounds
    return MAX_SHRINK_ROUNDS


def _state(f: Fit) -> bytes:
    """Everything :func:`apart` reads of a body: shape, axes, centre and size."""
    return f.shape.kind.encode() + f.axes.tobytes() + f.centre.tobytes() + f.size.tobytes()


def _regrow(fits: list[Fit], edges: set[tuple[int, int]], cover: F64) -> None:
    """Grow bodies toward the cover points none holds, wherever they stay separated.

    Separation cuts bodies back and can leave mesh between them uncovered; a neighbour may
    then take it instead. Each uncovered point goes to the body it lies nearest to (least
    shape level); a growth step is kept only if that body stays apart from non-adjacent
    bodies and within the adjacent overlap limit.
    """
    adjacent = {(min(a, b), max(a, b)) for a, b in edges}
    for _ in range(MAX_REGROW_ROUNDS):
        levels = np.array([f.level(cover) for f in fits])
        miss = (levels > 1.0 + COVERAGE_GROW).all(axis=0)
        if not miss.any():
            return
        nearest = np.argmin(levels[:, miss], axis=0)
        grew = False
        for i in (int(k) for k in np.unique(nearest)):
            trial = fits[i].copy()
            grow(trial, cover[miss][nearest == i])
            if _keeps_apart(trial, i, fits, adjacent):
                fits[i] = trial
                grew = True
        if not grew:
            return


def _keeps_apart(trial: Fit, i: int, fits: list[Fit], adjacent: set[tuple[int, int]]) -> bool:
    """True when ``trial`` in place of body i keeps every separation rule."""
    gap = 1.0 + SEPARATION_GAP
    for j, g in enumerate(fits):
        if j == i or vector_norm(g.centre - trial.centre) > (trial.reach() + g.reach()) * gap:
            continue
        if (min(i, j), max(i, j)) in adjacent:
            if overlap(trial, g) > ADJACENT_OVERLAP_LIMIT:
                return False
        elif not apart(trial, g):
            return False
    return True


def cover_sample(mesh: Mesh, rng: np.random.Generator) -> F64:
    """At most MAX_COVER_POINTS rigged vertices, the points whose coverage separation keeps."""
    verts = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.rig_mask, bool)]
    if len(verts) > MAX_COVER_POINTS:
        verts = verts[np.sort(rng.choice(len(verts), size=MAX_COVER_POINTS, replace=False))]
    return np.asarray(verts, np.float64)


def _shrink_pair(fits: list[Fit], a: int, b: int, cover: F64, held: NDArray[np.bool_]) -> bool:
    """Make the one cut (of either body, any CUT_MODES) that uncovers fewest points.

    Cuts face the other body. ``held`` (bodies, points) says which body holds which cover
    point; it is kept current. Returns False when neither body can shrink any more.
    """
    options = []
    total = held.sum(axis=0)
    grown = 1.0 + COVERAGE_GROW
    for i, j in ((a, b), (b, a)):
        alone = held[i] & (total - held[i] == 0)  # the points only body i holds
        trials = []
        for mode in CUT_MODES:
            trial = fits[i].copy()
            if _cut(trial, fits[j].centre - fits[i].centre, mode):
                trials.append(trial)
        if not trials:
            continue
        near = _near_cover(fits[i].centre, trials, cover, grown)
        for trial in trials:
            now = np.zeros(len(cover), bool)
            now[near] = within_level(trial.shape, trial.size, trial.centre, trial.axes,
                                     cover[near], grown)
            lost = int(np.count_nonzero(alone & ~now))
            options.append((lost, fits[i].volume(), i, trial, now))
    if not options:
        return False
    _, _, i, trial, now = min(options, key=lambda o: (o[0], o[1]))
    fits[i] = trial
    held[i] = now
    return True


def _near_cover(centre: F64, trials: list[Fit], cover: F64, grown: float) -> I64:
    """Indices of the cover points within a ball about ``centre`` holding every trial body
    grown to level ``grown`` (at least two when there are two: see
    :func:`shapes.within_level`)."""
    radius = max(vector_norm(t.centre - centre) + t.reach() * grown for t in trials)
    near = within_ball(cover - centre, radius * (1.0 + NEAR_SLACK))
    if len(near) == 1 and len(cover) > 1:
        near = np.array([near[0], 1 - min(int(near[0]), 1)])
    return near


def _cut(f: Fit, toward: F64, mode: str = "mixed") -> bool:
    """Shrink a body's extent facing world direction ``toward``, keeping the far side fixed.

    ``mixed`` cuts every local axis by how much it faces ``toward``; ``axial`` only the
    axis facing it most (a capsule's length), ``radial`` only the others (its radius).
    """
    n = vector_norm(toward)
    d = f.axes.T @ (toward / n) if n > EPS else np.array([0.0, 1.0, 0.0])
    w = d * d
    if mode != "mixed":
        major = np.zeros(3)
        major[f.shape.major_axis(w)] = 1.0
        w = w * major if mode == "axial" else w * (1.0 - major)
        w = w / max(float(w.sum()), EPS)
    old = f.size.copy()
    f.size, shift = f.shape.cut(f.size, f.floor, d, w, SHRINK_STEP)
    f.centre = f.centre + f.axes @ shift
    return bool(np.any(f.size < old - EPS))
