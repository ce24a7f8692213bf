"""Fixed loop constraints (welds) through every export: ragdoll.json (schema-valid, read
by Bullet), MJCF (a MuJoCo equality weld that really holds) and the GLB (a KHR physics
joint with every axis locked, validator-clean)."""

from __future__ import annotations

import dataclasses
import json
import math
import xml.etree.ElementTree as ET
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import ragdoll, samples, skinning
from autoragdoll.pipeline.export import gltf, mjcf, ragdoll_json
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import LoopConstraint, Mesh, Ragdoll, Skeleton, frozen_array
from tests.pipeline.test_gltf_export import assert_clean, validate
from tests.pipeline.test_physics_mujoco import _pivot_gaps, weld_drift

SCHEMA = Path(__file__).resolve().parents[2] / "openapi" / "ragdoll.schema.json"
WELDED = ("elbow_l", "elbow_r")  # two forearms, free to swing apart unless welded
DROP_HEIGHT = 0.9  # m, about half the humanoid's height
DROP_STEPS = 2000
HELD = math.radians(2.0)
FREE = math.radians(20.0)


@cache
def _case() -> tuple[Mesh, Skeleton, Ragdoll, Ragdoll]:
    """The humanoid's ragdoll, and the same with its shins welded at bind pose."""
    s = samples.make("humanoid")
    mesh, skel = samples.to_mesh(s), samples.true_skeleton(s)
    doll = ragdoll.run(mesh, skel, options=PipelineOptions())
    names = [b.name for b in doll.bodies]
    a, b = sorted(names.index(n) for n in WELDED)
    assert (a, b) not in ragdoll.adjacent_pairs(doll)
    pivot = 0.5 * (np.asarray(doll.bodies[a].position) + doll.bodies[b].position)
    weld = LoopConstraint(body1=a, body2=b, pivot=frozen_array(pivot), kind="fixed")
    welded = dataclasses.replace(doll, loops=doll.loops + (weld,),
                                 disabled_collisions=tuple(sorted({*doll.disabled_collisions, (a, b)})))
    return mesh, skel, doll, welded


def _doc(doll: Ragdoll, skel: Skeleton) -> dict[str, Any]:
    return dict(json.loads(ragdoll_json.to_json(doll, skel)))


def _drop(doll: Ragdoll, skel: Skeleton, doc: dict[str, Any]) -> tuple[float, float]:
    """Worst weld drift (rad) and pivot gap (m) of ``doc``'s constraints while ``doll``
    falls onto the floor in MuJoCo."""
    model = mujoco.MjModel.from_xml_string(mjcf.to_mjcf(doll, skel).decode())
    data = mujoco.MjData(model)
    data.qpos[:3] += np.asarray(doc["up_axis"]) * DROP_HEIGHT
    drift = gap = 0.0
    for _ in range(DROP_STEPS // 10):
        mujoco.mj_step(model, data, nstep=10)
        drift = max(drift, float(weld_drift(model, data, doc).max(initial=0.0)))
        gap = max(gap, float(_pivot_gaps(model, data, doc).max(initial=0.0)))
    assert np.isfinite(data.qpos).all()
    return drift, gap


def _welded_names(doll: Ragdoll) -> tuple[str, str]:
    weld = doll.loops[-1]
    return doll.bodies[weld.body1].name, doll.bodies[weld.body2].name


def test_weld_is_in_the_json_and_valid() -> None:
    _, skel, _, welded = _case()
    doc = _doc(welded, skel)
    jsonschema.validate(doc, json.loads(SCHEMA.read_text()))
    fixed = [(c["body1"], c["body2"]) for c in doc["loop_constraints"] if c["type"] == "fixed"]
    assert fixed == [_welded_names(welded)] and set(fixed[0]) == set(WELDED)
    assert list(_welded_names(welded)) in doc["disabled_collisions"]


def test_mujoco_weld_holds_the_pair_that_otherwise_swings_apart() -> None:
    _, skel, doll, welded = _case()
    xml = ET.fromstring(mjcf.to_mjcf(welded, skel))
    assert [(w.get("body1"), w.get("body2")) for w in xml.iter("weld")] == [_welded_names(welded)]
    doc = _doc(welded, skel)
    drift, gap = _drop(welded, skel, doc)
    assert drift < HELD, math.degrees(drift)
    assert gap < 0.01  # m: every tree joint and the weld stay connected
    free_drift, _ = _drop(doll, skel, doc)  # the same pair without the weld
    assert free_drift > FREE, math.degrees(free_drift)


def test_bullet_reads_the_weld_from_json() -> None:
    """Bullet built from ragdoll.json alone: one forearm, spun, turns the other with it."""
    pb = pytest.importorskip("pybullet")
    from tests.pipeline.test_physics_pybullet import STEP, build

    _, skel, _, welded = _case()
    doc = _doc(welded, skel)
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0.0, 0.0, 0.0, physicsClientId=client)
        pb.setTimeStep(STEP, physicsClientId=client)
        ids = build(client, doc)
        a, b = (ids[n] for n in WELDED)
        bind = [Rotation.from_quat(pb.getBasePositionAndOrientation(i, physicsClientId=client)[1])
                for i in (a, b)]
        pb.resetBaseVelocity(a, [0.0, 0.0, 1.0], [2.0, 0.0, 0.0], physicsClientId=client)
        for _ in range(240):
            pb.stepSimulation(physicsClientId=client)
        now = [Rotation.from_quat(pb.getBasePositionAndOrientation(i, physicsClientId=client)[1])
               for i in (a, b)]
        drift = ((now[0].inv() * now[1]) * (bind[0].inv() * bind[1]).inv()).magnitude()
        assert (now[0] * bind[0].inv()).magnitude() > math.radians(10.0)  # the push turned it
        assert drift < math.radians(3.0), math.degrees(drift)  # ~60 degrees without the weld
    finally:
        pb.disconnect(client)


def test_glb_weld_locks_every_axis_and_validates(tmp_path: Path) -> None:
    mesh, skel, _, welded = _case()
    glb = gltf.export_glb(mesh, skel, skinning.run(mesh, skel, options=PipelineOptions()), welded,
                          options=PipelineOptions())
    doc = gltf.read_json(glb)
    joints = doc["extensions"]["KHR_physics_rigid_bodies"]["physicsJoints"]
    node = next(n for n in doc["nodes"] if n.get("name", "").startswith("weld_")
                and "joint" in n.get("extensions", {}).get("KHR_physics_rigid_bodies", {}))
    limits = joints[node["extensions"]["KHR_physics_rigid_bodies"]["joint"]["joint"]]["limits"]
    assert {"linearAxes": [0, 1, 2], "min": 0.0, "max": 0.0} in limits
    assert {"angularAxes": [0, 1, 2], "min": 0.0, "max": 0.0} in limits
    assert_clean(validate(glb, tmp_path))


@pytest.mark.parametrize("kind", ["point", "fixed"])
def test_loop_kind_maps_to_its_mjcf_equality(kind: str) -> None:
    _, skel, _, welded = _case()
    last = dataclasses.replace(welded.loops[-1], kind=kind)
    doll = dataclasses.replace(welded, loops=welded.loops[:-1] + (last,))
    equality = ET.fromstring(mjcf.to_mjcf(doll, skel)).find("equality")
    assert equality is not None
    assert [e.tag for e in equality][-1] == ("connect" if kind == "point" else "weld")
