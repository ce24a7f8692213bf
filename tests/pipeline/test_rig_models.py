"""Issue 3 acceptance on real pipeline output: every shared model and every procedural figure.

Each case is one full ``run_pipeline`` (cached per session, shared with test_models.py for
the real meshes). Checked: the rigged GLB validates clean and its weights partition unity
over every vertex; non-adjacent bodies do not overlap; the default shape covers the mesh;
the project's own MJCF holds still at rest and survives a drop in MuJoCo.

Every model runs at its real size: a model whose file is not in metres gets the unit scale a
user would pass (model_runs.UNIT_SCALES: the fox in centimetres, a 10 cm cup, a 3 m
elephant). The drop is judged literally (from half the model's height, 4 s, end speed
< 0.05 m/s) for every model up to a person's height; a taller one (the elephant, the camel)
falls and topples for longer, and gets the dynamically similar reading: time and speed
limits scaled by sqrt(H / 1.8 m).
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from autoragdoll.pipeline import ragdoll, samples
from autoragdoll.pipeline.export import gltf
from autoragdoll.pipeline.orchestrator import run_pipeline
from autoragdoll.pipeline.results import PipelineResult, Ragdoll
from tests.conftest import require_shared_models, shared_model_files
from tests.pipeline.model_runs import run_model
from tests.pipeline.test_gltf_export import assert_clean, assert_skin_follows_bodies, validate
from tests.pipeline.test_physics_mujoco import (
    SETTLE_GRACE_SECONDS,
    _body_speeds,
    _lowest_points,
    _pivot_gaps,
    settle,
    weld_drift,
)

SAMPLE_CASES = [f"sample:{n}" for n in samples.NAMES]
MODEL_CASES = [p.name for p in shared_model_files()]
CASES = SAMPLE_CASES + (MODEL_CASES or ["(../shared/models absent)"])

MAX_NONADJACENT_OVERLAP = 0.01
MIN_COVERAGE = 0.95
OVERLAP_SAMPLES = 4000
WEIGHT_SUM_TOL = 1e-6
REST_SECONDS = 2.0
REST_MAX_SPEED = 1e-3  # m/s
DROP_SECONDS = 4.0  # then up to SETTLE_GRACE_SECONDS more to come to rest
END_MAX_SPEED = 0.05  # m/s
FLOOR_TOLERANCE = 0.01  # share of the model's height
PIVOT_TOLERANCE = 0.02  # share of the model's height
WELD_MAX_DRIFT = math.radians(5.0)  # a fixed loop constraint's relative turn in the drop
# Models taller than a person fall and topple for longer: time and speed limits scale as
# sqrt(H / this) (dynamic similarity under gravity); see the module docstring.
HUMAN_HEIGHT = 1.8
CHECK_EVERY = 10  # steps between speed / floor / pivot checks


@functools.cache
def _sample_run(name: str) -> PipelineResult:
    return run_pipeline(samples.to_mesh(samples.make(name)))


def case_run(case: str) -> PipelineResult:
    """The cached full pipeline run of a case ("sample:<figure>" or a shared model file)."""
    if case.startswith("sample:"):
        return _sample_run(case.split(":", 1)[1])
    require_shared_models()
    return run_model(case)


def _nonadjacent_overlap(doll: Ragdoll) -> float:
    """Worst intersection / smaller volume over body pairs that share no joint."""
    adjacent = ragdoll.adjacent_pairs(doll)
    centres = np.array([b.position for b in doll.bodies])
    reach = np.array([ragdoll.support_radius(b) for b in doll.bodies])
    worst = 0.0
    for a in range(len(doll.bodies)):
        for b in range(a + 1, len(doll.bodies)):
            near = np.linalg.norm(centres[a] - centres[b]) <= reach[a] + reach[b]
            if near and (a, b) not in adjacent:
                worst = max(worst, ragdoll.overlap_ratio(doll.bodies[a], doll.bodies[b],
                                                         samples=OVERLAP_SAMPLES))
    return worst


@pytest.mark.parametrize("case", CASES)
def test_rigged_glb_validates_and_weights_partition_unity(case: str, tmp_path: Path) -> None:
    res = case_run(case)
    assert_clean(validate(res.artifacts["rigged.glb"], tmp_path))
    w, j = np.asarray(res.skin.weights), np.asarray(res.skin.joints)
    assert w.shape == (len(res.mesh.vertices), 4) and j.shape == w.shape
    assert np.isfinite(w).all() and (w >= 0.0).all()
    assert np.allclose(w.sum(axis=1), 1.0, atol=WEIGHT_SUM_TOL)
    assert ((j >= 0) & (j < len(res.skeleton.names))).all()
    assert_skin_follows_bodies(gltf.read_json(res.artifacts["rigged.glb"]), res.skin)


@pytest.mark.parametrize("case", CASES)
def test_nonadjacent_bodies_do_not_overlap(case: str) -> None:
    doll = case_run(case).ragdoll
    assert _nonadjacent_overlap(doll) <= MAX_NONADJACENT_OVERLAP


@pytest.mark.parametrize("case", CASES)
def test_loops_close_at_the_cut_point(case: str) -> None:
    """Every skeleton loop's ends meet; its bodies are joined off the tree, collision-free,
    and MJCF carries one connect or weld each."""
    res = case_run(case)
    doll, skel = res.ragdoll, res.skeleton
    height = float(np.ptp(res.mesh.vertices @ np.asarray(res.mesh.up), axis=0))
    for a, b in skel.loops:
        assert np.linalg.norm(skel.positions[a] - skel.positions[b]) <= PIVOT_TOLERANCE * height
    tree = {(min(c.parent, c.child), max(c.parent, c.child)) for c in doll.constraints}
    for c in doll.loops:
        pair = (min(c.body1, c.body2), max(c.body1, c.body2))
        assert pair not in tree and pair in set(doll.disabled_collisions)
    assert mujoco.MjModel.from_xml_string(res.artifacts["ragdoll.xml"].decode()).neq == len(doll.loops)


def test_cup_handle_loop_is_closed_and_its_wall_welded() -> None:
    """The one shared model with a through-hole handle: its loop gets a point constraint and
    the two halves of its wall, split from one silhouette branch, a weld."""
    require_shared_models()
    kinds = [c.kind for c in case_run("coffee_cup.obj").ragdoll.loops]
    assert "point" in kinds, "the cup's handle loop is not closed"
    assert "fixed" in kinds, "the cup wall's halves are not welded"


@pytest.mark.parametrize("case", CASES)
def test_default_shape_covers_the_mesh(case: str) -> None:
    res = case_run(case)
    share = ragdoll.coverage(res.mesh, res.ragdoll)
    assert share >= MIN_COVERAGE, f"{case}: {share:.3f} of rigged vertices inside a body"


def _mujoco(res: PipelineResult) -> tuple[mujoco.MjModel, mujoco.MjData, dict[str, Any]]:
    model = mujoco.MjModel.from_xml_string(res.artifacts["ragdoll.xml"].decode())
    return model, mujoco.MjData(model), json.loads(res.artifacts["ragdoll.json"])


@pytest.mark.parametrize("case", CASES)
def test_mujoco_rest_nothing_moves(case: str) -> None:
    model, data, _ = _mujoco(case_run(case))
    model.opt.gravity[:] = 0.0
    mujoco.mj_forward(model, data)
    assert data.ncon == 0
    worst = 0.0
    for _ in range(int(REST_SECONDS / model.opt.timestep / CHECK_EVERY)):
        mujoco.mj_step(model, data, nstep=CHECK_EVERY)
        worst = max(worst, float(_body_speeds(model, data).max()))
    assert worst < REST_MAX_SPEED


@pytest.mark.parametrize("case", CASES)
def test_mujoco_drop_lands_intact_and_rests(case: str) -> None:
    model, data, doc = _mujoco(case_run(case))
    up = np.array(doc["up_axis"])
    mujoco.mj_forward(model, data)
    floor = float(data.geom_xpos[0] @ up)
    start_low = float(_lowest_points(model, data, up).min())
    height = float(-_lowest_points(model, data, -up).min() - start_low)
    scale = math.sqrt(max(height / HUMAN_HEIGHT, 1.0))
    data.qpos[:3] += up * 0.5 * height
    lowest, gap, drift = np.inf, 0.0, 0.0
    for _ in range(int(DROP_SECONDS * scale / model.opt.timestep / CHECK_EVERY)):
        mujoco.mj_step(model, data, nstep=CHECK_EVERY)
        lowest = min(lowest, float(_lowest_points(model, data, up).min()))
        gap = max(gap, float(_pivot_gaps(model, data, doc).max(initial=0.0)))
        drift = max(drift, float(weld_drift(model, data, doc).max(initial=0.0)))
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
    assert [int(w.number) for w in data.warning] == [0] * len(data.warning)
    assert lowest - floor > -FLOOR_TOLERANCE * height
    assert gap < PIVOT_TOLERANCE * height  # tree joints and loop constraints alike
    assert drift < WELD_MAX_DRIFT, f"a weld turned by {math.degrees(drift):.1f} degrees"
    assert settle(model, data, END_MAX_SPEED * scale, SETTLE_GRACE_SECONDS * scale) < END_MAX_SPEED * scale
    # It really fell: it touches the floor at the end, well below where it started.
    assert any(0 in (data.contact[k].geom1, data.contact[k].geom2) for k in range(data.ncon))
    assert _lowest_points(model, data, up).min() < start_low + 0.4 * height
