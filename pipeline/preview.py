"""Physics preview stage: the ragdoll (its own MJCF, ``ragdoll.xml``) dropped onto the floor
in MuJoCo, sampled as every skin joint's world pose.

The drop is the one the physics tests run: the root raised by half the model's height,
then about 3 s of simulation, sampled at 30 frames per second. Each MJCF body frame is
world-aligned at bind pose (origin at its pivot, the root's at its centre of mass), so a
body's motion is its frame's pose now times the inverse of its bind pose; a skin joint
moves with its own body, or with its nearest ancestor's when it has none (as in
rigged.glb), and a joint with neither stays at bind pose.

The preview runs ragdoll.xml with its noslip passes off (PREVIEW_NOSLIP_ITERATIONS). Those
passes stop the slow creep of resting contacts, which matters to a long simulation in an
engine but not to a 3 s picture, and they are most of the step's cost: on the octopus
sample the drop takes 0.29 s of CPU with them and 0.11 s without (1.4-6.2x, median 2.2x,
on the dev models), and its end pose moves by 0.1% of the model's height. Where a landing
is chaotic the end pose moves more (a median 2.9% of the height over the dev models), as
with any change to the step.

The simulation ends once the drop is at rest, and the frames left hold its pose: at rest,
no body moved over the last REST_WINDOW_SECONDS so much that, at that rate, the frames left
would carry it REST_DRIFT_SHARE of the model's height. Without noslip resting contacts
creep, so a drop seldom rests long before its end: on the 27 dev models 24 came to rest, at
a median 2.5 s, for 17% less CPU (the 1k bench humanoid 28%), and the held joints were at
most 0.36% of the height (median 0.15%) from where the full 3 s took them.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco  # imported with the module, never mid-job (a time limit could cut an import short)
import numpy as np
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline.export import mjcf
from autoragdoll.pipeline.results import F64, Mesh, PhysicsPreview, Progress, Ragdoll, Skeleton

PREVIEW_SECONDS = 3.0
PREVIEW_FPS = 30
DROP_HEIGHT_SHARE = 0.5  # the root starts this share of the model's height above bind pose
PREVIEW_NOSLIP_ITERATIONS = 0  # ragdoll.xml's own noslip passes are off in the preview
PROGRESS_EVERY_FRAMES = 10
# At rest: over the last REST_WINDOW_SECONDS no body moved so much that the frames left, at
# that rate, would move it by REST_DRIFT_SHARE of the model's height; those frames then hold
# the pose (the drop's simulation ends there).
REST_WINDOW_SECONDS = 1.0 / 3.0
REST_DRIFT_SHARE = 0.0025
# Called with the model and its data after every step (see run's ``monitor``).
Monitor = Callable[[mujoco.MjModel, mujoco.MjData], None]


def driving_bodies(doll: Ragdoll, skel: Skeleton) -> list[int]:
    """For each skin joint, the body it moves with (own body, else nearest ancestor's; -1: none)."""
    parents = np.asarray(skel.parents, np.int64)
    own = {int(b.joint): i for i, b in enumerate(doll.bodies)}
    out: list[int] = []
    for j in range(len(parents)):
        k = j
        while k >= 0 and k not in own:
            k = int(parents[k])
        out.append(own[k] if k >= 0 else -1)
    return out


def run(mesh: Mesh, skel: Skeleton, doll: Ragdoll, *, seconds: float = PREVIEW_SECONDS,
        fps: int = PREVIEW_FPS, progress: Progress | None = None,
        model_xml: bytes | None = None, rest_share: float = REST_DRIFT_SHARE,
        monitor: Monitor | None = None) -> PhysicsPreview:
    """Simulate the drop and sample every joint's world rotation and position.

    ``progress(f)`` is called with the share of the frames done every
    PROGRESS_EVERY_FRAMES frames (it may raise to stop the run). ``model_xml`` is
    ``mjcf.to_mjcf(doll, skel)`` when already made. Once the drop is at rest (see
    REST_DRIFT_SHARE; ``rest_share=0`` never) the remaining frames hold its pose.
    ``monitor(model, data)`` is called after every step (the drop then steps one step a
    call: the same states, more slowly); bench/bench_preview.py measures with it.
    """
    report = progress or (lambda f: None)
    xml = mjcf.to_mjcf(doll, skel) if model_xml is None else model_xml
    model = mujoco.MjModel.from_xml_string(xml.decode())
    model.opt.noslip_iterations = PREVIEW_NOSLIP_ITERATIONS
    data = mujoco.MjData(model)
    up = np.asarray(doll.up, np.float64)
    up = up / np.linalg.norm(up)
    heights = np.asarray(mesh.vertices, np.float64) @ up
    height = float(np.ptp(heights)) if len(heights) else 0.0
    data.qpos[:3] += up * DROP_HEIGHT_SHARE * height
    mujoco.mj_forward(model, data)
    ids = np.array([model.body(b.name).id for b in doll.bodies], np.int64)
    bind_origin = np.array([mjcf.body_origin(doll, i) for i in range(len(doll.bodies))])
    frames = int(round(seconds * fps)) + 1
    times = np.arange(frames, dtype=np.float64) / fps
    rots = np.zeros((frames, len(ids), 3, 3))
    origins = np.zeros((frames, len(ids), 3))
    points = np.zeros((frames, 2 * len(ids), 3))  # every body's frame origin and centre of mass
    window = max(1, int(round(REST_WINDOW_SECONDS * fps)))
    steps, rest = 0, -1
    for f, t in enumerate(times):
        if rest < 0:
            steps += _step_to(model, data, float(t), monitor)
            rots[f] = data.xmat[ids].reshape(-1, 3, 3)
            origins[f] = data.xpos[ids]
            points[f, :len(ids)], points[f, len(ids):] = origins[f], data.xipos[ids]
            if _at_rest(points[: f + 1], frames - 1 - f, window, rest_share * height):
                rest = f
        else:
            rots[f], origins[f] = rots[rest], origins[rest]
        if f % PROGRESS_EVERY_FRAMES == 0:
            report(f / frames)
    finite = bool(np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel)))
    positions, quats = _joint_poses(doll, skel, rots, origins, bind_origin)
    return PhysicsPreview(
        times=times, rotations=quats, positions=positions,
        diagnostics={"seconds": float(times[-1]), "fps": fps, "steps": steps,
                     "timestep": float(model.opt.timestep), "finite": finite,
                     "rest_time": float(times[rest]) if rest >= 0 else None,
                     "end_speed": float(np.abs(data.qvel).max()) if data.qvel.size else 0.0,
                     "warnings": int(sum(int(w.number) for w in data.warning))},
    )


def _step_to(model: mujoco.MjModel, data: mujoco.MjData, t: float,
             monitor: Monitor | None = None) -> int:
    """Step the simulation to time ``t`` (to half a step); the number of steps taken.
    ``monitor``, when given, sees every step."""
    # The steps in one call: its clock advances as MuJoCo's does (time += timestep a step),
    # so the frames see the same states as stepping one at a time.
    dt = float(model.opt.timestep)
    clock, n = float(data.time), 0
    while clock < t - 0.5 * dt:
        clock += dt
        n += 1
    if n and monitor is None:
        mujoco.mj_step(model, data, n)
    elif monitor is not None:
        for _ in range(n):
            mujoco.mj_step(model, data)
            monitor(model, data)
    while data.time < t - 0.5 * dt:  # never taken while the clocks agree
        mujoco.mj_step(model, data)
        if monitor is not None:
            monitor(model, data)
        n += 1
    return n


def _at_rest(points: F64, frames_left: int, window: int, tolerance: float) -> bool:
    """Whether the last frame's points moved so little over the ``window`` frames before it
    that ``frames_left`` more frames at that rate would move none by ``tolerance``."""
    if frames_left <= 0 or len(points) <= window:
        return False
    d = points[-window - 1:] - points[-1]
    x, y, z = d[..., 0], d[..., 1], d[..., 2]  # np.linalg.norm's sums, in its order
    moved = math.sqrt(float((x * x + y * y + z * z).max()))
    return moved * frames_left / window < tolerance


def _joint_poses(doll: Ragdoll, skel: Skeleton, rots: F64, origins: F64, bind_origin: F64
                 ) -> tuple[F64, F64]:
    """(f, j, 3) joint world positions and (f, j, 4) xyzw world rotations (bind = identity)."""
    drive = np.asarray(driving_bodies(doll, skel), np.int64)
    bind = np.asarray(skel.positions, np.float64)
    frames, joints = rots.shape[0], len(drive)
    positions = np.broadcast_to(bind, (frames, joints, 3)).copy()
    quats = np.zeros((frames, joints, 4))
    quats[..., 3] = 1.0
    moving = np.flatnonzero(drive >= 0)
    if len(moving):
        b = drive[moving]
        r = rots[:, b]  # (f, m, 3, 3)
        offset = bind[moving] - bind_origin[b]  # joint relative to its body's bind origin
        positions[:, moving] = origins[:, b] + np.einsum("fmij,mj->fmi", r, offset)
        flat = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat()
        quats[:, moving] = flat.reshape(frames, len(moving), 4)
    return positions, _continuous(quats)


def _continuous(quats: F64) -> F64:
    """Flip signs so consecutive keys of each joint lie in one hemisphere (w >= 0 at the start)."""
    q = quats.copy()
    q[0] *= np.where(q[0, :, 3:4] < 0.0, -1.0, 1.0)
    for f in range(1, len(q)):
        flip = np.einsum("ji,ji->j", q[f], q[f - 1]) < 0.0
        q[f, flip] *= -1.0
    return q

