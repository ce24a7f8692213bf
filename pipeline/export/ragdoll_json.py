"""ragdoll.json: the engine-neutral ragdoll document (schema: openapi/ragdoll.schema.json).

A pure serialiser: every value is the :class:`Ragdoll` result's own, rounded.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from autoragdoll.pipeline.results import Body, Constraint, LoopConstraint, Ragdoll, Skeleton

FORMAT = "autoragdoll.ragdoll"
VERSION = 1
SIGNIFICANT_DIGITS = 6


def to_json(doll: Ragdoll, skel: Skeleton) -> bytes:
    """Deterministic UTF-8 JSON bytes of the ragdoll (fixed key order, 6 significant digits)."""
    return (json.dumps(document(doll, skel), indent=2, allow_nan=False) + "\n").encode("utf-8")


def document(doll: Ragdoll, skel: Skeleton) -> dict[str, Any]:
    """The ragdoll as a JSON-ready dict, in the schema's field order."""
    names = [b.name for b in doll.bodies]
    up = np.asarray(doll.up, np.float64)
    loops = ({"loop_constraints": [_loop(c, names) for c in doll.loops]} if doll.loops else {})
    return {
        "format": FORMAT,
        "version": VERSION,
        "units": {"length": "m", "mass": "kg", "time": "s", "angle": "rad"},
        "up_axis": _vec(up),
        "gravity": _vec(-doll.gravity * up),
        "root": names[doll.root],
        "damping_model": "bullet_fraction_per_second",
        "bodies": [_body(b, skel) for b in doll.bodies],
        "constraints": [_constraint(c, names) for c in doll.constraints],
        **loops,
        "disabled_collisions": [[names[a], names[b]] for a, b in doll.disabled_collisions],
    }


def _loop(c: LoopConstraint, names: list[str]) -> dict[str, Any]:
    return {"type": c.kind, "body1": names[c.body1], "body2": names[c.body2],
            "pivot": _vec(c.pivot)}


def _num(x: float) -> float:
    """Round to SIGNIFICANT_DIGITS significant digits; -0.0 becomes 0.0."""
    v = float(f"{float(x):.{SIGNIFICANT_DIGITS}g}")
    if not math.isfinite(v):
        raise ValueError(f"ragdoll value is not finite: got {x!r}")
    return v + 0.0


def _vec(a: Any) -> list[float]:
    return [_num(x) for x in np.asarray(a, np.float64).ravel()]


def _shape(b: Body) -> dict[str, Any]:
    s = np.asarray(b.size, np.float64)
    if b.shape == "ellipsoid":
        return {"type": "ellipsoid", "radii": _vec(s)}
    if b.shape == "capsule":
        return {"type": "capsule", "radius": _num(s[0]), "half_height": _num(s[1])}
    if b.shape == "sphere":
        return {"type": "sphere", "radius": _num(s[0])}
    if b.shape == "box":
        return {"type": "box", "half_extents": _vec(s)}
    raise ValueError(f"unknown body shape {b.shape!r}")


def _body(b: Body, skel: Skeleton) -> dict[str, Any]:
    f = b.friction
    return {
        "name": b.name,
        "bone": skel.names[b.joint],
        "shape": _shape(b),
        "position": _vec(b.position),
        "rotation": _vec(b.rotation),
        "mass": _num(b.mass),
        "inertia": _vec(b.inertia),
        "linear_damping": _num(b.linear_damping),
        "angular_damping": _num(b.angular_damping),
        "friction": {"sliding": _num(f.sliding), "torsional": _num(f.torsional),
                     "rolling": _num(f.rolling)},
    }


def _constraint(c: Constraint, names: list[str]) -> dict[str, Any]:
    return {
        "type": "cone_twist",
        "parent": names[c.parent],
        "child": names[c.child],
        "pivot": _vec(c.pivot),
        "twist_axis": _vec(c.twist_axis),
        "swing_axis1": _vec(c.swing_axis1),
        "swing_axis2": _vec(c.swing_axis2),
        "swing_span1": _num(c.swing_span1),
        "swing_span2": _num(c.swing_span2),
        "twist_span": _num(c.twist_span),
        "friction_torque": _num(c.friction_torque),
    }
