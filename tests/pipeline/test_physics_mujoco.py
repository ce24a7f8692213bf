"""Physics proof in MuJoCo: the project's own MJCF holds still at rest and survives a drop."""

from __future__ import annotations

import json
from functools import cache
from typing import Any

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import ragdoll, samples
from autoragdoll.pipeline.export import mjcf, ragdoll_json
from autoragdoll.pipeline.options import PipelineOptions

SAMPLES = ("humanoid", "quadruped", "octopus")
REST_SECONDS = 2.0
REST_MAX_SPEED = 1e-3  # m/s
DROP_SECONDS = 4.0
CHECK_EVERY = 5  # steps between floor / pivot checks
FLOOR_TOLERANCE = 0.01  # share of the model's height
PIVOT_TOLERANCE = 0.02  # share of the model's height
END_MAX_SPEED = 0.05  # m/s
# A landing may still be rocking when DROP_SECONDS is up (its trajectory is chaotic and moves
# with the engine's version); it must come to rest within this much more time.
SETTLE_GRACE_SECONDS = 2.0


@cache
def _build(name: str, shape: str) -> tuple[bytes, dict[str, Any]]:
    s = samples.make(name)
    mesh, skel = samples.to_mesh(s), samples.true_skeleton(s)
    doll = ragdoll.run(mesh, skel, options=PipelineOptions(shape=shape))
    return mjcf.to_mjcf(doll, skel), json.loads(ragdoll_json.to_json(doll, skel))


def _model(name: str, shape: str = "capsule") -> tuple[mujoco.MjModel, mujoco.MjData, dict[str, Any]]:
    xml, doc = _build(name, shape)
    model = mujoco.MjModel.from_xml_string(xml.decode())
    return model, mujoco.MjData(model), doc


def _body_speeds(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    v = np.zeros(6)
    out = []
    for b in range(1, model.nbody):
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, b, v, 0)
        out.append(np.linalg.norm(v[3:]))
    return np.array(out)


def settle(model: mujoco.MjModel, data: mujoco.MjData, max_speed: float, seconds: float) -> float:
    """Step on, at most `seconds`, until every body is slower than `max_speed`; the last speed."""
    speed = float(_body_speeds(model, data).max())
    end = data.time + seconds
    while speed >= max_speed and data.time < end:
        mujoco.mj_step(model, data, nstep=CHECK_EVERY)
        speed = float(_body_speeds(model, data).max())
    return speed


def _lowest_points(model: mujoco.MjModel, data: mujoco.MjData, up: np.ndarray) -> np.ndarray:
    """Lowest point along up of every non-plane geom."""
    out = []
    for g in range(model.ngeom):
        kind, size = model.geom_type[g], model.geom_size[g]
        if kind == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        r = data.geom_xmat[g].reshape(3, 3)
        d = r.T @ up
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            h = size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            h = size[0] + size[1] * abs(d[2])
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            h = float(np.sqrt(((d * size) ** 2).sum()))
        else:
            h = float((np.abs(d) * size).sum())
        out.append(data.geom_xpos[g] @ up - h)
    return np.array(out)


def _local_pivots(doc: dict[str, Any]) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """Each tree and loop constraint's two body names and its pivot in either body's frame
    ((n, 3) each), from ragdoll.json."""
    bodies = {b["name"]: b for b in doc["bodies"]}

    def local(name: str, p: np.ndarray) -> np.ndarray:
        b = bodies[name]
        return Rotation.from_quat(b["rotation"]).as_matrix().T @ (p - np.array(b["position"]))

    pairs = [(c["parent"], c["child"], c["pivot"]) for c in doc["constraints"]]
    pairs += [(c["body1"], c["body2"], c["pivot"]) for c in doc.get("loop_constraints", [])]
    la = np.array([local(a, np.array(p)) for a, _, p in pairs]).reshape(-1, 3)
    lb = np.array([local(b, np.array(p)) for _, b, p in pairs]).reshape(-1, 3)
    return [a for a, _, _ in pairs], [b for _, b, _ in pairs], la, lb


def weld_drift(model: mujoco.MjModel, data: mujoco.MjData, doc: dict[str, Any]) -> np.ndarray:
    """Angle (rad) by which each fixed loop constraint's relative rotation left bind pose."""
    bodies = {b["name"]: b for b in doc["bodies"]}
    out = []
    for c in doc.get("loop_constraints", []):
        if c["type"] != "fixed":
            continue
        bind = [Rotation.from_quat(bodies[n]["rotation"]) for n in (c["body1"], c["body2"])]
        now = [Rotation.from_matrix(data.ximat[model.body(n).id].reshape(3, 3))
               for n in (c["body1"], c["body2"])]
        out.append(((now[0].inv() * now[1]) * (bind[0].inv() * bind[1]).inv()).magnitude())
    return np.array(out)


def _pivot_gaps(model: mujoco.MjModel, data: mujoco.MjData, doc: dict[str, Any]) -> np.ndarray:
    """World distance between each pivot as carried by the parent and by the child."""
    key = (id(model), id(doc))
    if key not in _PIVOTS:  # bodies' ids and local pivots, once per model and document
        names_a, names_b, la, lb = _local_pivots(doc)
        ids_a = np.array([model.body(n).id for n in names_a], np.int64)
        ids_b = np.array([model.body(n).id for n in names_b], np.int64)
        _PIVOTS.clear()
        _PIVOTS[key] = (model, doc, ids_a, ids_b, la, lb)
    _, _, ids_a, ids_b, la, lb = _PIVOTS[key]
    rot = data.ximat.reshape(-1, 3, 3)
    wa = data.xipos[ids_a] + np.einsum("nij,nj->ni", rot[ids_a], la)
    wb = data.xipos[ids_b] + np.einsum("nij,nj->ni", rot[ids_b], lb)
    return np.asarray(np.linalg.norm(wa - wb, axis=1))


# The last model's pivots (the model and document are kept so their ids stay theirs).
_PIVOTS: dict[tuple[int, int], tuple[Any, ...]] = {}


@pytest.mark.parametrize("shape", ["capsule", "ellipsoid", "box"])
@pytest.mark.parametrize("name", SAMPLES)
def test_bind_pose_matches_ragdoll_json(name: str, shape: str) -> None:
    model, data, doc = _model(name, shape)
    mujoco.mj_forward(model, data)
    for b in doc["bodies"]:
        i = model.body(b["name"]).id
        assert np.allclose(data.xipos[i], b["position"], atol=1e-5)
        assert np.allclose(data.ximat[i].reshape(3, 3), Rotation.from_quat(b["rotation"]).as_matrix(),
                           atol=1e-5)
        assert model.body_mass[i] == pytest.approx(b["mass"], rel=1e-5)
    assert np.allclose(_pivot_gaps(model, data, doc), 0.0, atol=1e-5)
    assert all(model.jnt_limited[j] for j in range(model.njnt) if model.jnt_type[j] == 3)
    # The root's six degrees of freedom carry its own damping; hinges the joint friction.
    root = next(b for b in doc["bodies"] if b["name"] == doc["root"])
    lin = -np.log(1.0 - root["linear_damping"]) * root["mass"]
    ang = -np.log(1.0 - root["angular_damping"]) * max(root["inertia"])
    assert np.allclose(model.dof_damping[:6], [lin] * 3 + [ang] * 3, rtol=1e-4)
    for c in doc["constraints"]:
        for tag in ("twist", "swing1", "swing2"):
            dof = model.jnt_dofadr[model.joint(f"{c['child']}_{tag}").id]
            assert model.dof_frictionloss[dof] == pytest.approx(c["friction_torque"], rel=1e-4)


@pytest.mark.parametrize("shape", ["capsule", "ellipsoid", "box"])
@pytest.mark.parametrize("name", SAMPLES)
def test_rest_nothing_moves_by_itself(name: str, shape: str) -> None:
    model, data, _ = _model(name, shape)
    model.opt.gravity[:] = 0.0
    mujoco.mj_forward(model, data)
    assert data.ncon == 0
    worst = 0.0
    for _ in range(int(REST_SECONDS / model.opt.timestep)):
        mujoco.mj_step(model, data)
        worst = max(worst, float(_body_speeds(model, data).max()))
    assert worst < REST_MAX_SPEED


@pytest.mark.parametrize("name", SAMPLES)
def test_drop_lands_intact_and_comes_to_rest(name: str) -> None:
    model, data, doc = _model(name)
    up = np.array(doc["up_axis"])
    mujoco.mj_forward(model, data)
    floor = float(data.geom_xpos[0] @ up)
    start_low = _lowest_points(model, data, up).min()
    height = float(-_lowest_points(model, data, -up).min() - start_low)
    data.qpos[:3] += up * 0.5 * height
    lowest, gap = np.inf, 0.0
    for step in range(int(DROP_SECONDS / model.opt.timestep)):
        mujoco.mj_step(model, data)
        if step % CHECK_EVERY == 0:
            lowest = min(lowest, float(_lowest_points(model, data, up).min()))
            gap = max(gap, float(_pivot_gaps(model, data, doc).max()))
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    assert [int(w.number) for w in data.warning] == [0] * len(data.warning)
    assert lowest - floor > -FLOOR_TOLERANCE * height
    assert gap < PIVOT_TOLERANCE * height
    assert settle(model, data, END_MAX_SPEED, SETTLE_GRACE_SECONDS) < END_MAX_SPEED
    # It really fell onto the floor: it touches it at the end, well below where it started.
    assert any(0 in (data.contact[k].geom1, data.contact[k].geom2) for k in range(data.ncon))
    assert _lowest_points(model, data, up).min() < start_low + 0.5 * height - 0.1 * height


def test_joint_limits_are_as_stiff_as_contacts() -> None:
    model, _, doc = _model("humanoid")
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 3 * len(doc["constraints"])
    floor = model.geom("floor").id
    for j in hinges:
        assert np.allclose(model.jnt_solref[j], model.geom_solref[floor])
        assert np.allclose(model.jnt_solimp[j][:3], model.geom_solimp[floor][:3])
        # joint friction holds with the contacts' time constant too
        assert np.allclose(model.dof_solref[model.jnt_dofadr[j]], model.geom_solref[floor])


def test_a_millimetre_model_loads_and_steps() -> None:
    """A figure 1.75 mm tall (a file in the wrong unit; an armature's 0.01 scale left on an
    unskinned mesh gives the same for a centimetre figure's fingers): its bodies' inertias
    fall below MuJoCo's mjMINVAL, which MuJoCo refuses; ragdoll.xml's floors (BOUND_MASS,
    BOUND_INERTIA) let it load and fall, finite."""
    scale = 0.001
    from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline

    tm = samples.make("humanoid").mesh.copy()
    tm.apply_scale(scale)
    res = run_pipeline(MeshSource(tm.export(file_type="glb"), "glb"),
                       PipelineOptions(physics_preview=False))
    assert min(float(np.min(b.inertia)) for b in res.ragdoll.bodies) < mujoco.mjMINVAL
    model = mujoco.MjModel.from_xml_string(res.artifacts["ragdoll.xml"].decode())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    start = float(data.xpos[1:, 1].mean())
    mujoco.mj_step(model, data, 200)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.xpos))
    assert float(data.xpos[1:, 1].mean()) < start  # it falls


# MuJoCo clamps a time constant below two time steps (refsafe), silently softening contacts
# and limits; ragdoll.xml's stay clear of that floor by this factor.
REFSAFE_MARGIN = 1.4


@pytest.mark.parametrize("name", SAMPLES)
def test_contact_time_constant_is_clear_of_mujocos_floor(name: str) -> None:
    model, _, _ = _model(name)
    least = REFSAFE_MARGIN * 2.0 * model.opt.timestep
    assert model.geom_solref[model.geom("floor").id][0] > least
    assert all(model.jnt_solref[j][0] > least for j in range(model.njnt))
    assert all(model.dof_solref[d][0] > least for d in range(model.nv))
