"""A stout quadruped whose legs are short beside its body keeps them."""

from __future__ import annotations

import numpy as np
import trimesh

from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline


def _capsule(a: tuple[float, float, float], b: tuple[float, float, float],
             radius: float) -> trimesh.Trimesh:
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    cap = trimesh.creation.capsule(height=float(np.linalg.norm(b_ - a_)), radius=radius,
                                   count=[16, 16])
    cap.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], b_ - a_))
    return cap.apply_translation(0.5 * (a_ + b_))


def test_a_pig_stands_on_four_short_legs() -> None:
    """A body 0.8 wide on legs reaching 0.3 below it: each leg is shorter than the body is
    wide where it joins, which prunes a side growth, but it stands on the ground straight
    down, so it is a leg: four ground contacts, a quadruped with four feet."""
    body = _capsule((-0.5, 0.75, 0.0), (0.5, 0.75, 0.0), 0.4)
    legs = [_capsule((x, 0.5, z), (x, 0.12, z), 0.1) for x in (-0.5, 0.5) for z in (-0.2, 0.2)]
    head = trimesh.creation.icosphere(subdivisions=3, radius=0.3).apply_translation((1.05, 0.9, 0.0))
    pig = trimesh.boolean.union([body, *legs, head], engine="manifold")
    res = run_pipeline(MeshSource(pig.export(file_type="glb"), "glb"),
                       PipelineOptions(physics_preview=False))
    evidence = res.diagnostics["skeleton"]["classification"]
    assert res.skeleton.classification == "quadruped", evidence
    assert evidence["ground_contacts"] == 4
    feet = [n for n in res.skeleton.names if n.endswith("_foot")]
    assert len(feet) == 4
    for name in feet:
        assert float(res.skeleton.positions[res.skeleton.names.index(name)][1]) < 0.3, name
