"""A shape the first look does not see as a biped is looked at again along its thinnest
horizontal direction (a four-legged animal's exact side, a walker's front); the better of
the two skeletons is kept."""

from __future__ import annotations

import numpy as np
import trimesh

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline


def _stag() -> samples.Sample:
    """The sample quadruped (body along x, legs at z = +-0.17) with two antlers branching
    0.55 m out to each side: its largest projection is 28 degrees off its side."""
    base = samples.make("quadruped")
    n = 16
    parts = [samples._capsule((0.95, 1.4, 0.0), (1.0, 2.1, z), 0.035, n) for z in (0.55, -0.55)]
    parts += [samples._capsule((1.0, 1.8, 0.6 * z), (1.35, 2.0, 1.1 * z), 0.03, n)
              for z in (0.55, -0.55)]
    tm = trimesh.boolean.union([base.mesh, samples._to_trimesh(parts, n)], engine="manifold")
    return samples.Sample(tm, base.joints, base.parents, "quadruped")


def test_an_antlered_quadruped_is_rigged_from_its_exact_side() -> None:
    """Seen 28 degrees off its side the tail lay behind the hind legs and the template found
    none; from the exact side it finds the tail, out to the sample's tail tip."""
    res = run_pipeline(samples.to_mesh(_stag()), PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "quadruped"
    view = np.asarray(res.projection.basis[2])
    assert abs(view[2]) > np.cos(np.radians(3.0)), view  # along the legs' left-right axis
    assert "tail" in skel.quadruped
    tail = [skel.positions[skel.names.index(n)] for r, n in skel.quadruped.items()
            if r.startswith("tail")]
    assert min(p[0] for p in tail) < -0.7  # the sample's tail runs back to x = -0.85
    feet = [skel.positions[skel.names.index(n)] for r, n in skel.quadruped.items()
            if r.endswith("_foot")]
    assert sorted(np.sign(np.round([p[0] for p in feet], 1)).tolist()) == [-1, -1, 1, 1]


def _bull() -> samples.Sample:
    """The sample quadruped with horns 0.7 m out to each side of its head and two packs
    0.6 m out from its hips: low (0.78 as tall as long), seen best 31 degrees off its side."""
    base = samples.make("quadruped")
    n = 16
    parts = [samples._capsule((0.95, 1.42, 0.0), (1.05, 1.5, z), 0.04, n) for z in (0.7, -0.7)]
    parts += [samples._capsule((-0.45, 0.95, 0.0), (-0.45, 1.0, z), 0.05, n) for z in (0.6, -0.6)]
    tm = trimesh.boolean.union([base.mesh, samples._to_trimesh(parts, n)], engine="manifold")
    return samples.Sample(tm, base.joints, base.parents, "quadruped")


def _to_bones(points: np.ndarray, joints: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """(p,) distance from each point to the nearest bone segment."""
    a, b = joints[bones[:, 0]], joints[bones[:, 1]]
    ab = b - a
    t = np.clip(np.einsum("pbk,bk->pb", points[:, None] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)


def test_a_low_horned_quadruped_is_also_rigged_from_its_exact_side() -> None:
    """Not standing (under 0.8 as tall as long), it had no second look: the skeleton of the
    oblique view stood 1.4% of its length off the sample's bones on average (chamfer, both
    ways); from its exact side, under 1%."""
    sample = _bull()
    res = run_pipeline(samples.to_mesh(sample), PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "quadruped"
    view = np.asarray(res.projection.basis[2])
    assert abs(view[2]) > np.cos(np.radians(3.0)), view
    truth = samples.true_skeleton(sample)
    longest = float(np.ptp(res.mesh.vertices, axis=0).max())
    j2b = 0.5 * (_to_bones(skel.positions, truth.positions, truth.bones).mean()
                 + _to_bones(truth.positions, skel.positions, skel.bones).mean()) / longest
    assert j2b < 0.01, j2b
