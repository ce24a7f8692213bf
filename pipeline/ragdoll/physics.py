"""Physics parameters: gravity, damping by body size, joint and contact friction.

Everything here is a property of the ragdoll the stage returns: the exports write these
values, they do not compute them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from autoragdoll.pipeline.ragdoll.shapes import EPS, shape_of, vector_norm
from autoragdoll.pipeline.results import F64, ContactFriction

GRAVITY = 9.81
# Damping rates (1/s) are these gains over the body's time constant sqrt(L/g); the angular
# gain is twice the damping ratio of a body swinging about its joint.
LINEAR_DAMPING_GAIN = 0.02
ANGULAR_DAMPING_GAIN = 1.2
MAX_DAMPING = 0.999
# Joint friction torque: this share of the gravity torque of everything a joint carries.
JOINT_FRICTION_SHARE = 0.1
# Contact friction: Coulomb sliding coefficient; torsional and rolling friction are lengths
# (the lever arm of the contact patch), these shares of the model's height, or of the body's
# own radius where that is more (see contact_friction).
SLIDING_FRICTION = 0.9
TORSIONAL_FRICTION_SHARE = 0.02
ROLLING_FRICTION_SHARE = 0.01
ROUND_FRICTION_SHARE = 0.2


def damping(length: float) -> tuple[float, float]:
    """(linear, angular) damping of a body of characteristic length L (m), Bullet-style.

    A body's own time constant is T = sqrt(L / g): small bodies swing fast (a pendulum of
    length L has angular frequency 1 / T). The damping rate is a gain over T (rate = k / T,
    1/s), so every body swings with the same damping ratio, about k / 2 (0.6 for the
    angular gain): small bodies settle as fast, relative to their own motion, as large ones
    instead of chattering. The result is the fraction of velocity removed per second,
    d = 1 - exp(-rate), clamped to [0, MAX_DAMPING] (Bullet's setDamping convention:
    v *= (1 - d) ** dt). The rate form, for engines that take one (PhysX, Jolt, Rapier,
    MuJoCo), is -ln(1 - d).
    """
    t = math.sqrt(max(length, EPS) / GRAVITY)
    lin = 1.0 - math.exp(-LINEAR_DAMPING_GAIN / t)
    ang = 1.0 - math.exp(-ANGULAR_DAMPING_GAIN / t)
    return min(lin, MAX_DAMPING), min(ang, MAX_DAMPING)


def joint_friction(tree: Sequence[tuple[int, int]], child: int, pivot: F64,
                   masses: Sequence[float], positions: Sequence[F64]) -> float:
    """Coulomb friction torque (N m) of the joint of body ``child``, about each of its axes.

    ``tree`` lists the (parent, child) body pairs of the joints, parents before children.
    JOINT_FRICTION_SHARE of the largest gravity torque its child side can exert about the
    pivot (g times the sum of mass times pivot distance over the child body and everything
    below it). Below 1 the limbs still swing freely under their own weight; a ragdoll that
    has landed is held in its pose instead of creeping, as dry friction in real joints does.
    """
    pivot = np.asarray(pivot, np.float64)
    below = {child}
    for parent, kid in tree:
        if parent in below:
            below.add(kid)
    moment = sum(masses[k] * vector_norm(np.asarray(positions[k]) - pivot) for k in below)
    return JOINT_FRICTION_SHARE * GRAVITY * moment


def vertical_span(up: F64, shapes: Sequence[str], sizes: Sequence[F64], axes: Sequence[F64],
                  positions: Sequence[F64]) -> tuple[float, float]:
    """Lowest and highest point along ``up`` of bodies (kinds, sizes, world axes, centres)."""
    up = np.asarray(up, np.float64)
    lows, highs = [], []
    d_world = up / max(vector_norm(up), EPS)
    for kind, size, ax, pos in zip(shapes, sizes, axes, positions, strict=True):
        h = shape_of(kind).support(np.asarray(size), ax.T @ d_world)
        c = float(np.asarray(pos) @ up)
        lows.append(c - h)
        highs.append(c + h)
    return min(lows), max(highs)


def model_friction(span: tuple[float, float]) -> ContactFriction:
    """The model-wide contact friction (the floor's) of a model spanning ``span`` along up:
    SLIDING_FRICTION, and torsional and rolling arms as shares of its height."""
    low, high = span
    height = max(high - low, EPS)
    return ContactFriction(SLIDING_FRICTION, TORSIONAL_FRICTION_SHARE * height,
                           ROLLING_FRICTION_SHARE * height)


def contact_friction(model: ContactFriction, kind: str, size: F64) -> ContactFriction:
    """A body's contact friction: the model's, with arms at least ROUND_FRICTION_SHARE of
    the body's contact radius.

    Rolling and torsional friction are the lever arm at which the normal force resists
    rolling and spinning (MuJoCo's condim 6 coefficients, Bullet's rolling and spinning
    friction, PhysX/Jolt/Rapier lack them and damp instead). The arm is the larger of
    ROLLING_FRICTION_SHARE (TORSIONAL_FRICTION_SHARE) of the model's height and
    ROUND_FRICTION_SHARE of the body's radius (a box's or ellipsoid's smallest half size):
    the rigid shape stands in for soft flesh whose contact patch widens with its radius, so
    a big round trunk rocks to rest instead of rolling on. Engines that combine two bodies'
    coefficients take the larger (MuJoCo does).
    """
    own = ROUND_FRICTION_SHARE * shape_of(kind).contact_radius(np.asarray(size, np.float64))
    return ContactFriction(model.sliding, max(model.torsional, own), max(model.rolling, own))
