"""ragdoll.xml: the ragdoll as a MuJoCo MJCF model (nested bodies, limited hinge joints).

Frames: the MJCF world is the mesh's world frame (gravity along -up, the floor plane normal
to up). Every MJCF body frame is world-aligned at bind pose: the root body's origin is its
centre of mass, every other body's origin is its joint pivot, so each body's ``pos`` is its
pivot relative to the parent's origin and ``qpos0`` (all joint angles zero) is the bind pose.

Joints: each cone twist becomes three hinges through the pivot, about the constraint's
twist axis, swing axis 1 and swing axis 2, limited to +-twist_span, +-swing_span1 and
+-swing_span2. (A MuJoCo ball joint takes one limit on the total rotation angle and would
have to use max(swing) for every direction; three hinges keep each span.) Joint damping is
the child's angular damping rate -ln(1 - d) times the inertia it swings (its subtree's)
about the pivot, so the
Bullet-style damping of ragdoll.json carries over; armature adds a share of that inertia
for stability of light bodies. Each hinge's frictionloss is the constraint's friction_torque.
The root moves on three world slides and a ball (not a free joint, whose one damping would
serve translation and rotation alike), damped by the root body's own linear and angular
damping. Joint limits are as stiff as contacts (same solref and solimp): a limb resting
against both a limit and the floor otherwise chatters between the softer limit and the
stiffer contact. Each hinge's friction loss takes the contacts' time constant too (at
MuJoCo's default of 20 ms a limb held by joint friction creeps under its weight). A loop's
point constraint is an equality ``connect`` (a ball socket without limits) at its pivot, a
fixed one an equality ``weld`` holding the bodies' relative pose at qpos0 (the bind pose),
both as stiff as contacts; their pairs' contacts are excluded.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np

from autoragdoll.pipeline.results import F64, Body, Constraint, ContactFriction, Ragdoll, Skeleton

# Time step (s) of a person-sized model. The drop's cost is its number of steps; at 2 ms the
# contacts and limits keep the 6 ms time constant they had at 1 ms (CONTACT_STEPS halved),
# and the drop lands, separates and settles as at 1 ms on every dev model.
MAX_TIMESTEP = 0.002
# Height (m) of a person, the size MAX_TIMESTEP is chosen for.
REFERENCE_HEIGHT = 1.8
# Time step: at most this share of the smallest body's time constant sqrt(L / g).
TIMESTEP_SHARE = 1.0 / 20.0
# Floor plane: below the lowest body point by this share of the model's height.
FLOOR_CLEARANCE = 0.005
ARMATURE_SHARE = 0.1
# Contact time constant in time steps (MuJoCo needs at least 2).
CONTACT_STEPS = 3
# Contact impedance: stiffer than MuJoCo's default (0.9 0.95) so landings sink in less.
SOLIMP = "0.95 0.99 0.001"
DIGITS = 6
# Lengths (m) are taken as at least this in time steps and clearances (degenerate models).
MIN_LENGTH = 1e-9
# Contact solver: elliptic friction cones, friction constraints this much stiffer than normal
# ones, and noslip passes, so resting contacts stick as Coulomb friction in rigid-body
# engines does (MuJoCo's soft contacts otherwise creep).
IMPRATIO = 10.0
# MuJoCo refuses bodies whose mass or inertia is below mjMINVAL (1e-15): the bones of a
# millimetre-sized model (or a centimetre one's fingers) have less. These floors are far
# below any body of a model a few centimetres or more tall, which they leave alone.
BOUND_MASS = 1e-12  # kg
BOUND_INERTIA = 1e-14  # kg m^2
NOSLIP_ITERATIONS = 5


def to_mjcf(doll: Ragdoll, skel: Skeleton) -> bytes:
    """MuJoCo XML bytes for the ragdoll (deterministic)."""
    up = np.asarray(doll.up, np.float64)
    root = ET.Element("mujoco", model="autoragdoll")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true",
                  boundmass=_f(BOUND_MASS), boundinertia=_f(BOUND_INERTIA))
    ET.SubElement(root, "option", timestep=_f(_timestep(doll)), gravity=_v(-doll.gravity * up),
                  integrator="implicitfast", cone="elliptic", impratio=_f(IMPRATIO),
                  noslip_iterations=str(NOSLIP_ITERATIONS))
    default = ET.SubElement(root, "default")
    ET.SubElement(default, "geom", condim="6", friction=_friction(doll.friction),
                  solref=_v(_contact_solref(doll)),
                  solimp=SOLIMP)
    ET.SubElement(default, "joint", solreflimit=_v(_contact_solref(doll)), solimplimit=SOLIMP,
                  solreffriction=_v(_contact_solref(doll)))
    world = ET.SubElement(root, "worldbody")
    low, high = doll.vertical_span
    floor_h = low - FLOOR_CLEARANCE * max(high - low, MIN_LENGTH)
    ET.SubElement(world, "geom", name="floor", type="plane", size="0 0 1", pos=_v(floor_h * up),
                  zaxis=_v(up))
    by_child = {c.child: c for c in doll.constraints}
    children: dict[int, list[int]] = {}
    for c in doll.constraints:
        children.setdefault(c.parent, []).append(c.child)
    _add_body(world, doll, doll.root, np.zeros(3), by_child, children)
    contact = ET.SubElement(root, "contact")
    for a, b in doll.disabled_collisions:
        ET.SubElement(contact, "exclude", body1=doll.bodies[a].name, body2=doll.bodies[b].name)
    if doll.loops:
        equality = ET.SubElement(root, "equality")
        for loop in doll.loops:
            # connect's anchor is in body1's frame, weld's in body2's (relpose at qpos0)
            frame = loop.body1 if loop.kind == "point" else loop.body2
            anchor = np.asarray(loop.pivot, np.float64) - body_origin(doll, frame)
            ET.SubElement(equality, "connect" if loop.kind == "point" else "weld",
                          body1=doll.bodies[loop.body1].name, body2=doll.bodies[loop.body2].name,
                          anchor=_v(anchor), solref=_v(_contact_solref(doll)), solimp=SOLIMP)
    ET.indent(root)
    return bytes(ET.tostring(root, encoding="utf-8", xml_declaration=False)) + b"\n"


def body_origin(doll: Ragdoll, index: int) -> F64:
    """World origin of a body's MJCF frame at bind pose: its pivot, or the root's centre."""
    for c in doll.constraints:
        if c.child == index:
            return np.asarray(c.pivot, np.float64)
    return np.asarray(doll.bodies[index].position, np.float64)


def _add_body(parent_el: ET.Element, doll: Ragdoll, i: int, parent_origin: F64,
              by_child: dict[int, Constraint], children: dict[int, list[int]]) -> None:
    body = doll.bodies[i]
    origin = body_origin(doll, i)
    el = ET.SubElement(parent_el, "body", name=body.name, pos=_v(origin - parent_origin))
    if i in by_child:
        _add_hinges(el, doll, by_child[i], origin)
    else:
        _add_root_joints(el, body)
    q = _wxyz(body.rotation)
    centre = np.asarray(body.position, np.float64) - origin
    ET.SubElement(el, "inertial", pos=_v(centre), quat=_v(q), mass=_f(body.mass),
                  diaginertia=_v(body.inertia))
    ET.SubElement(el, "geom", {"name": body.name, **_geom(body, centre, q),
                               "friction": _friction(body.friction)})
    for k in children.get(i, []):
        _add_body(el, doll, k, origin, by_child, children)


def _add_hinges(el: ET.Element, doll: Ragdoll, c: Constraint, origin: F64) -> None:
    child = doll.bodies[c.child]
    inertia = _subtree_inertia(doll, c.child, origin)
    rate = -math.log(1.0 - child.angular_damping)
    axes = (("twist", c.twist_axis, c.twist_span), ("swing1", c.swing_axis1, c.swing_span1),
            ("swing2", c.swing_axis2, c.swing_span2))
    for tag, axis, span in axes:
        ET.SubElement(
            el, "joint", name=f"{child.name}_{tag}", type="hinge", pos="0 0 0", axis=_v(axis),
            range=f"{_f(-span)} {_f(span)}", limited="true", damping=_f(rate * inertia),
            armature=_f(ARMATURE_SHARE * inertia), frictionloss=_f(c.friction_torque),
        )


def _add_root_joints(el: ET.Element, body: Body) -> None:
    """Six free degrees of freedom for the root: slides along world X, Y, Z and a ball.

    A MuJoCo free joint takes one damping for all six; split, the slides carry the root's
    linear damping rate times its mass and the ball its angular rate times its largest moment,
    the root body's own damping in ragdoll.json.
    """
    lin = -math.log(1.0 - body.linear_damping) * body.mass
    ang = -math.log(1.0 - body.angular_damping) * float(np.max(body.inertia))
    for k, axis in enumerate(("x", "y", "z")):
        ET.SubElement(el, "joint", name=f"{body.name}_{axis}", type="slide", pos="0 0 0",
                      axis=_v(np.eye(3)[k]), damping=_f(lin))
    ET.SubElement(el, "joint", name=f"{body.name}_rotation", type="ball", pos="0 0 0",
                  damping=_f(ang))


def _subtree_inertia(doll: Ragdoll, index: int, pivot: F64) -> float:
    """Largest moment of the body and everything below it about the pivot (kg m^2)."""
    below = {index}
    for c in doll.constraints:  # parents precede children
        if c.parent in below:
            below.add(c.child)
    total = 0.0
    for k in below:
        b = doll.bodies[k]
        reach = float(np.linalg.norm(np.asarray(b.position) - pivot))
        total += float(np.max(b.inertia)) + b.mass * reach * reach
    return total


def _geom(body: Body, centre: F64, q: F64) -> dict[str, str]:
    s = np.asarray(body.size, np.float64)
    if body.shape == "capsule":
        y = body.axes[:, 1] * float(s[1])
        return {"type": "capsule", "size": _f(s[0]), "fromto": _v(np.concatenate([centre - y, centre + y]))}
    if body.shape == "sphere":
        return {"type": "sphere", "size": _f(s[0]), "pos": _v(centre)}
    return {"type": body.shape, "size": _v(s), "pos": _v(centre), "quat": _v(q)}


def _timestep(doll: Ragdoll) -> float:
    """MAX_TIMESTEP, or less for models whose smallest body has a short time constant.

    Under gravity a model's clock runs as sqrt(height), so the cap scales by
    sqrt(height / REFERENCE_HEIGHT): a 0.2 m bunny and an 80 m camel step (and, through
    CONTACT_STEPS, land) the way a person does.
    """
    length = min(2.0 * float(np.max(b.size)) for b in doll.bodies)
    low, high = doll.vertical_span
    cap = MAX_TIMESTEP * math.sqrt(max(high - low, MIN_LENGTH) / REFERENCE_HEIGHT)
    return min(cap, TIMESTEP_SHARE * math.sqrt(max(length, MIN_LENGTH) / doll.gravity))


def _friction(f: ContactFriction) -> str:
    """MuJoCo's sliding, torsional and rolling friction (it takes the larger per pair): the
    model-wide one on the default geom (the floor's), each body's own on its geom."""
    return _v([f.sliding, f.torsional, f.rolling])


def _contact_solref(doll: Ragdoll) -> tuple[float, float]:
    """Stiff contacts (time constant a few steps, the least MuJoCo allows stably), critically damped."""
    return CONTACT_STEPS * _timestep(doll), 1.0


def _wxyz(q_xyzw: F64) -> F64:
    q = np.asarray(q_xyzw, np.float64)
    return np.array([q[3], q[0], q[1], q[2]])


def _f(x: float) -> str:
    v = float(f"{float(x):.{DIGITS}g}") + 0.0
    return repr(v) if v != int(v) or abs(v) >= 1e15 else str(int(v))


def _v(a: object) -> str:
    return " ".join(_f(x) for x in np.asarray(a, np.float64).ravel())
