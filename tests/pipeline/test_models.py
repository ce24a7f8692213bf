"""Acceptance sweep over the real models in ../shared/models (skipped in a fresh clone)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from tests.conftest import SHARED_MODELS, require_shared_models, shared_model_files
from tests.pipeline.model_runs import HUMANOIDS, QUADRUPEDS, UNIT_SCALES, run_model
from tests.pipeline.skeleton_checks import has_spine, leaves

MODELS = [p.name for p in shared_model_files()] or ["(../shared/models absent)"]
# Joints of a model with an open surface: at most this share of the rigged box's diagonal
# outside that box, and from the surface (measured worst: 0.007 and 0.14, teapot).
OPEN_BOX_MARGIN = 0.02
OPEN_SURFACE_REACH = 0.2


@pytest.mark.parametrize("name", MODELS)
def test_model_rigs_without_crash_and_joints_inside(name: str) -> None:
    require_shared_models()
    res = run_model(name)
    skel = res.skeleton
    assert len(skel.names) >= 2
    assert np.isfinite(skel.positions).all()
    assert set(res.artifacts) >= {"skeleton.json", "timings.json", "diagnostics.json"}
    keep = res.mesh.rig_mask[res.mesh.faces].all(axis=1)
    rig = trimesh.Trimesh(res.mesh.vertices, res.mesh.faces[keep], process=False)
    share = float(np.mean(rig.contains(skel.positions)))
    if rig.is_watertight:
        assert share == 1.0, f"{name}: {share:.2%} of joints inside"
    else:  # containment is undefined on an open surface: joints stay in its box, near it
        verts = res.mesh.vertices[res.mesh.rig_mask]
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        size = float(np.linalg.norm(hi - lo))
        outside = np.maximum(lo - skel.positions, 0.0) + np.maximum(skel.positions - hi, 0.0)
        assert np.linalg.norm(outside, axis=1).max() <= OPEN_BOX_MARGIN * size, name
        _, dist, _ = trimesh.proximity.closest_point(rig, skel.positions)
        assert dist.max() <= OPEN_SURFACE_REACH * size, f"{name}: a joint {dist.max():.3g} off"


@pytest.mark.parametrize("name", HUMANOIDS)
def test_humanoid_gets_a_spine(name: str) -> None:
    require_shared_models()
    assert has_spine(run_model(name).skeleton)


@pytest.mark.parametrize("name", QUADRUPEDS)
def test_quadruped_gets_legs_and_head(name: str) -> None:
    require_shared_models()
    skel = run_model(name).skeleton
    h = skel.positions[leaves(skel)] @ skel.up
    lo, hi = float((res_v := run_model(name).mesh.vertices @ skel.up).min()), float(res_v.max())
    feet = int(np.sum(h < lo + 0.25 * (hi - lo)))
    assert feet >= 4, f"{name}: {feet} feet"
    assert len(leaves(skel)) >= 5


def test_octopus_gets_eight_arms() -> None:
    require_shared_models()
    skel = run_model("octopus.obj").skeleton
    assert len(leaves(skel)) >= 8


def test_camel_rigs_the_same_in_file_units_and_in_metres() -> None:
    """The camel (co-circular outline samples, bones at equal distance from vertices) once
    rigged differently at another scale: its file units and metres now give one rig."""
    require_shared_models()
    metres = run_model("camel.obj")
    scale = UNIT_SCALES["camel.obj"]
    path = SHARED_MODELS / "camel.obj"
    raw = run_pipeline(MeshSource(path.read_bytes(), "obj"), PipelineOptions())
    assert np.allclose(raw.skeleton.positions * scale, metres.skeleton.positions, rtol=0, atol=1e-9)
    assert np.array_equal(raw.skeleton.vertex_joint, metres.skeleton.vertex_joint)
    for a, b in zip(raw.ragdoll.bodies, metres.ragdoll.bodies, strict=True):
        assert a.name == b.name
        assert np.allclose(np.asarray(a.size) * scale, b.size, rtol=1e-6)
        assert np.allclose(np.asarray(a.position) * scale, b.position, rtol=0, atol=1e-7)
    assert raw.ragdoll.diagnostics["coverage"] == pytest.approx(metres.ragdoll.diagnostics["coverage"])


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("name", ["elephant.obj", "armadillo_low.obj", "knight_low.off"])
def test_a_closed_models_default_mass_is_water_times_its_volume_for_any_seed(
        name: str, seed: int) -> None:
    """However its bodies came out (the seed changes the fits' samples), a watertight
    model weighs 1000 kg/m^3 times its enclosed volume."""
    require_shared_models()
    path = SHARED_MODELS / name
    res = run_pipeline(MeshSource(path.read_bytes(), path.suffix.lstrip(".")),
                       PipelineOptions(seed=seed, physics_preview=False))
    assert res.mesh.watertight
    volume = trimesh.Trimesh(res.mesh.vertices, res.mesh.faces, process=False).volume
    total = sum(b.mass for b in res.ragdoll.bodies)
    assert total == pytest.approx(1000.0 * volume, rel=1e-6)


@pytest.mark.parametrize("name", ["rignet_9477_girl.obj", "teapot.obj"])
def test_inside_tests_give_the_same_answer_on_every_call(name: str) -> None:
    """Open meshes (overlapping shells, a lid's gap) leave some parity rays undecided; the
    inside test, and so ``joints_inside``, must not then depend on chance (trimesh's
    contains_points retries those along a random direction)."""
    from autoragdoll.pipeline.geometry import RigSurface

    require_shared_models()
    res = run_model(name)
    surface = RigSurface.build(res.mesh)
    lo, hi = surface.mesh.bounds
    pts = np.vstack([res.skeleton.positions,
                     lo + np.random.default_rng(5).random((2000, 3)) * (hi - lo)])
    first = surface.contains(pts)
    for _ in range(5):
        assert np.array_equal(surface.contains(pts), first)
