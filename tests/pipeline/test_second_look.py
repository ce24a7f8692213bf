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
