"""A torso the chordal axis found but the biped template could not dress (a fish's forked
tail taken for a pelvis and legs) is dropped: the axis is pruned again with no torso, and
the shape is rigged as what it is, with no humanoid names on it."""

from __future__ import annotations

import numpy as np
import pytest

from autoragdoll.pipeline import biped_template, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline


def test_a_torso_no_template_fits_is_pruned_away(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the template refusing every shape, the T-posed sample's axis still finds a torso;
    the skeleton is then built from the axis pruned with none: no pelvis, chest or neck
    named on a shape that is no biped, and every joint inside the mesh."""
    monkeypatch.setattr(biped_template, "build", lambda *a, **k: None)
    mesh = samples.to_mesh(samples.make("humanoid"))
    res = run_pipeline(mesh, PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "other"
    assert res.axis.diagnostics["humanoid"] is False
    assert not {"pelvis", "chest", "neck"} & set(skel.names), skel.names
    assert not any(r for r in res.axis.node_role)
    assert skel.diagnostics["joints_inside"] == 1.0
    # the generic tree still spans the figure: hands, feet and head each have a joint near
    tips = np.array([[0.82, 1.42, 0.0], [-0.82, 1.42, 0.0], [0.12, 0.09, 0.0],
                     [-0.12, 0.09, 0.0], [0.0, 1.64, 0.0]])
    near = np.linalg.norm(skel.positions[None] - tips[:, None], axis=2).min(axis=1)
    assert near.max() < 0.3, near  # chain tips are dropped: the last joint is a bend
