"""JSON documents: skeleton.json and the deterministic JSON encoding every artifact uses."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from autoragdoll.pipeline.results import Skeleton

DIGITS = 6  # decimals kept in JSON coordinates: micrometres for a metre-sized model


def dumps(doc: Any) -> bytes:
    """Deterministic, pretty JSON bytes with a trailing newline."""
    return (json.dumps(_plain(doc), indent=2, sort_keys=False, allow_nan=False) + "\n").encode()


def _plain(x: Any) -> Any:
    """Convert numpy scalars and arrays to JSON types, rounding floats."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "iub":  # exact already: skip the per-element walk
            return x.tolist()
        return _plain(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = round(float(x), DIGITS)
        return 0.0 if v == 0 else v
    return x


def up_axis_name(up: Any) -> str:
    """'+y', '-z', ... for an axis-aligned unit vector; the vector itself otherwise."""
    u = np.asarray(up, np.float64)
    k = int(np.argmax(np.abs(u)))
    if abs(abs(u[k]) - 1.0) < 1e-6:
        return ("+" if u[k] > 0 else "-") + "xyz"[k]
    return ",".join(f"{c:.6f}" for c in u)


def skeleton_json(skel: Skeleton) -> bytes:
    """skeleton.json: joints (name, parent, world position), root, up axis, body plan, facing,
    the humanBone or quadruped role maps, vertex segments."""
    joints = [
        {"name": n, "parent": None if p < 0 else skel.names[p], "position": pos}
        for n, p, pos in zip(skel.names, skel.parents.tolist(), skel.positions, strict=True)
    ]
    return dumps({
        "joints": joints,
        "root": skel.names[skel.root],
        "up_axis": up_axis_name(skel.up),
        "classification": skel.classification,
        "forward": None if skel.forward is None else skel.forward,
        **({"humanoid": skel.humanoid} if skel.humanoid else {}),
        **({"quadruped": skel.quadruped} if skel.quadruped else {}),
        "vertex_segments": skel.vertex_joint,
    })
