"""A second engine: Bullet (pybullet) builds the ragdoll from ragdoll.json alone and it holds still.

Only the JSON document is read (no MJCF, no pipeline objects): shapes, world poses, masses,
damping, pivots and the collision-disabled pairs. pybullet exposes no cone-twist limits, so
each constraint is a point-to-point (ball) joint at its pivot; the rest test needs no limits.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.pipeline.test_rig_models import SAMPLE_CASES, case_run

pb = pytest.importorskip("pybullet", reason="pybullet (the dev extra) is not installed")

REST_SECONDS = 2.0
REST_MAX_SPEED = 1e-3  # m/s
STEP = 1.0 / 240.0
# Bullet's capsules run along local Z; ragdoll.json's along local Y.
Y_TO_Z = Rotation.from_euler("x", -90.0, degrees=True)


def _shape(client: int, shape: dict[str, Any]) -> tuple[int, Rotation]:
    """A collision shape and the rotation from the shape's own frame to the body frame."""
    kind = shape["type"]
    if kind == "capsule":
        sid = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=shape["radius"],
                                      height=2.0 * shape["half_height"], physicsClientId=client)
        return sid, Y_TO_Z.inv()
    if kind == "sphere":
        return pb.createCollisionShape(pb.GEOM_SPHERE, radius=shape["radius"],
                                       physicsClientId=client), Rotation.identity()
    if kind == "box":
        return pb.createCollisionShape(pb.GEOM_BOX, halfExtents=shape["half_extents"],
                                       physicsClientId=client), Rotation.identity()
    raise ValueError(f"no Bullet primitive for shape {kind!r}")


def build(client: int, doc: dict[str, Any]) -> dict[str, int]:
    """Bodies (with contact friction), ball joints (tree and point loop constraints), welds
    (fixed loop constraints) and collision filters from a ragdoll.json document."""
    ids: dict[str, int] = {}
    poses: dict[str, Rotation] = {}
    for b in doc["bodies"]:
        sid, local = _shape(client, b["shape"])
        rot = Rotation.from_quat(b["rotation"])
        ids[b["name"]] = pb.createMultiBody(
            baseMass=b["mass"], baseCollisionShapeIndex=sid, basePosition=b["position"],
            baseOrientation=(rot * local).as_quat().tolist(), physicsClientId=client)
        poses[b["name"]] = rot * local
        friction = b["friction"]
        pb.changeDynamics(ids[b["name"]], -1, linearDamping=b["linear_damping"],
                          angularDamping=b["angular_damping"], lateralFriction=friction["sliding"],
                          spinningFriction=friction["torsional"], rollingFriction=friction["rolling"],
                          physicsClientId=client)
    centres = {b["name"]: np.array(b["position"]) for b in doc["bodies"]}
    for c in doc["constraints"]:
        pivot = np.array(c["pivot"])
        frames = [poses[n].inv().apply(pivot - centres[n]).tolist() for n in (c["parent"], c["child"])]
        pb.createConstraint(ids[c["parent"]], -1, ids[c["child"]], -1, pb.JOINT_POINT2POINT,
                            [0, 0, 0], frames[0], frames[1], physicsClientId=client)
    for c in doc.get("loop_constraints", []):
        pivot = np.array(c["pivot"])
        pair = (c["body1"], c["body2"])
        frames = [poses[n].inv().apply(pivot - centres[n]).tolist() for n in pair]
        if c["type"] == "point":
            pb.createConstraint(ids[pair[0]], -1, ids[pair[1]], -1, pb.JOINT_POINT2POINT,
                                [0, 0, 0], frames[0], frames[1], physicsClientId=client)
            continue
        assert c["type"] == "fixed", c["type"]
        turns = [poses[n].inv().as_quat().tolist() for n in pair]  # world axes at bind pose
        pb.createConstraint(ids[pair[0]], -1, ids[pair[1]], -1, pb.JOINT_FIXED, [0, 0, 0],
                            frames[0], frames[1], turns[0], turns[1], physicsClientId=client)
    for a, b in doc["disabled_collisions"]:
        pb.setCollisionFilterPair(ids[a], ids[b], -1, -1, 0, physicsClientId=client)
    return ids


# coffee_cup.obj: a shared model whose ragdoll.json carries loop constraints (point ones
# closing its handle, a fixed one welding its wall's halves).
@pytest.mark.parametrize("case", [*SAMPLE_CASES, "coffee_cup.obj"])
def test_bullet_ragdoll_from_json_holds_still(case: str) -> None:
    doc = json.loads(case_run(case).artifacts["ragdoll.json"])
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0.0, 0.0, 0.0, physicsClientId=client)
        pb.setTimeStep(STEP, physicsClientId=client)
        ids = build(client, doc)
        assert len(ids) == len(doc["bodies"])
        assert pb.getNumConstraints(physicsClientId=client) == (
            len(doc["constraints"]) + len(doc.get("loop_constraints", [])))
        worst = 0.0
        for _ in range(int(REST_SECONDS / STEP)):
            pb.stepSimulation(physicsClientId=client)
            for body in ids.values():
                lin, _ = pb.getBaseVelocity(body, physicsClientId=client)
                worst = max(worst, float(np.linalg.norm(lin)))
        for body in ids.values():
            pos, _ = pb.getBasePositionAndOrientation(body, physicsClientId=client)
            assert np.all(np.isfinite(pos))
        assert worst < REST_MAX_SPEED
    finally:
        pb.disconnect(client)
