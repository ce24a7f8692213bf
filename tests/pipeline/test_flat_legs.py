"""A figure the biped template fits whose legs are flat against its round torso (a tall
fish's fins, a drone's blades) is no biped: it is built again without the template. A
cut-out figure, flat all through, is still one."""

from __future__ import annotations

import manifold3d
import numpy as np
import trimesh

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline


def _finned() -> samples.Sample:
    """The T-posed sample's torso, head and arms on two flat plates 0.02 m thick, 0.13 m
    wide at the hip, in place of legs."""
    n = 16
    j = samples.humanoid(n).joints
    parts = [samples._blob([(-0.11, 0.98, 0.0), (0.11, 0.98, 0.0), (-0.14, 1.38, 0.0),
                            (0.14, 1.38, 0.0)], 0.11, n),
             samples._capsule(j["chest"], j["neck"], 0.055, n),
             manifold3d.Manifold.sphere(0.11, n).translate((0.0, 1.64, 0.0))]
    for s in ("_l", "_r"):
        x = 1.0 if s == "_l" else -1.0
        parts += [samples._capsule(j["shoulder" + s], j["elbow" + s], 0.05, n),
                  samples._capsule(j["elbow" + s], j["hand" + s], 0.04, n),
                  samples._blob([(x * 0.04, 0.95, 0.0), (x * 0.17, 0.95, 0.0),
                                 (x * 0.06, 0.05, 0.0), (x * 0.2, 0.05, 0.0)], 0.01, n)]
    return samples.Sample(samples._to_trimesh(parts, n), {}, {}, "other")


def test_flat_legs_under_a_round_torso_make_no_biped() -> None:
    res = run_pipeline(samples.to_mesh(_finned()), PipelineOptions(physics_preview=False))
    assert res.skeleton.classification == "other"
    assert not res.skeleton.humanoid
    assert res.skeleton.diagnostics["joints_inside"] == 1.0


def test_a_cut_out_figure_flat_all_through_is_still_a_biped() -> None:
    """The T-posed sample pressed to a fifth of its depth: legs as flat as its torso."""
    base = samples.make("humanoid")
    flat = base.mesh.copy()
    flat.apply_transform(np.diag([1.0, 1.0, 0.2, 1.0]))
    sample = samples.Sample(trimesh.Trimesh(flat.vertices, flat.faces), base.joints,
                            base.parents, base.kind)
    res = run_pipeline(samples.to_mesh(sample), PipelineOptions(physics_preview=False))
    assert res.skeleton.classification == "biped"
    solid = res.skeleton.diagnostics["classification"]["biped_leg_solidity"]
    assert solid > 0.5, solid
