"""With no template (a spider, a crab), the trunk that bends evenly along its length is the
body, not the long thin legs its longest paths run through: a leg keeps its bend (the knee)
and its middle joints, and gets no evenly spaced trunk joints."""

from __future__ import annotations

import numpy as np

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline


def _spider() -> tuple[samples.Sample, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """A 0.56 m long body (0.16 m radius) with four pairs of knee-bent legs 0.02 m thick
    reaching 0.6 m out to each side; and each leg's hip, knee and foot."""
    n = 16
    parts = [samples._blob([(0, 0.3, 0.12), (0, 0.3, -0.12)], 0.16, n)]
    legs = []
    for k in range(4):
        for s in (1, -1):
            z, a = 0.15 - 0.1 * k, np.radians(60 - 40 * k)
            hip = np.array([0.08 * s, 0.3, z])
            knee = np.array([0.35 * s, 0.45, z + 0.2 * np.sin(a)])
            foot = np.array([0.6 * s, 0.0, z + 0.5 * np.sin(a)])
            parts += [samples._capsule(tuple(hip), tuple(knee), 0.02, n),
                      samples._capsule(tuple(knee), tuple(foot), 0.018, n)]
            legs.append((hip, knee, foot))
    return samples.Sample(samples._to_trimesh(parts, n), {}, {}, "other"), legs


def _to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1)


def test_a_spiders_legs_are_limbs_not_trunk() -> None:
    """Each leg carries at most three joints outside the body (one was five: trunk joints
    spaced evenly along the legs its longest paths run through), and one at its knee."""
    sample, legs = _spider()
    res = run_pipeline(samples.to_mesh(sample), PipelineOptions(physics_preview=False))
    skel = res.skeleton
    assert skel.classification == "other"
    assert skel.diagnostics["joints_inside"] == 1.0
    pos = np.asarray(skel.positions)
    out = pos[np.abs(pos[:, 0]) > 0.15]  # off the body
    for hip, knee, foot in legs:
        near = out[np.minimum(_to_segment(out, hip, knee), _to_segment(out, knee, foot)) < 0.05]
        places = np.unique(np.round(near, 2), axis=0)  # a junction's two joints count once
        assert 1 <= len(places) <= 3, (hip, places)
        assert np.linalg.norm(near - knee, axis=1).min() < 0.08, hip
