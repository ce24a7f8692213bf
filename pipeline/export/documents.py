"""JSON documents: skeleton.json and the deterministic JSON encoding every artifact uses."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from autoragdoll.pipeline.results import Skeleton

DIGITS = 6  # decimals kept in JSON coordinates: micrometres for a metre-sized model


LONG_LIST = 256  # integer arrays at least this long are rendered outside json.dumps
INDENT = 2


def dumps(doc: Any) -> bytes:
    """Deterministic, pretty JSON bytes with a trailing newline.

    Long integer arrays (per-vertex labels) are the same text json.dumps would write, one
    element a line, but rendered in one join instead of its per-element Python walk.
    """
    long: list[Any] = []
    text = json.dumps(_plain(doc, long), indent=INDENT, sort_keys=False, allow_nan=False)
    parts = text.split(_MARK_TEXT)
    if long and len(parts) == len(long) + 1:  # else a string held the mark: keep the plain text
        out = [parts[0]]
        for rest in parts[1:]:
            k, tail = rest.split('"', 1)
            line = out[-1][out[-1].rfind("\n") + 1:]
            pad = " " * (len(line) - len(line.lstrip(" ")))
            out[-1] = out[-1][:-1]  # the placeholder's opening quote
            out.append(_int_list(long[int(k)], pad) + tail)
        text = "".join(out)
    elif long:
        text = json.dumps(_plain(doc), indent=INDENT, sort_keys=False, allow_nan=False)
    return (text + "\n").encode()


_MARK = "\x00long:"  # placeholder prefix of a long array (a NUL no document string holds)
_MARK_TEXT = json.dumps(_MARK)[1:-1]


def _int_list(values: Any, pad: str) -> str:
    """json.dumps(values, indent=INDENT) at nesting indentation ``pad``."""
    if len(values) == 0:
        return "[]"
    inner = "\n" + pad + " " * INDENT
    if values.dtype.kind == "b":
        items = np.where(values, "true", "false").tolist()
    elif int(values.min()) >= 0 and int(values.max()) < len(values):  # labels: a table of texts
        table = np.array([str(i) for i in range(int(values.max()) + 1)], dtype=object)
        items = table[values].tolist()
    else:
        items = list(map(str, values.tolist()))
    return "[" + inner + ("," + inner).join(items) + "\n" + pad + "]"


def _plain(x: Any, long: list[Any] | None = None) -> Any:
    """Convert numpy scalars and arrays to JSON types, rounding floats; long 1-d integer
    arrays go to ``long`` (when given), a placeholder string in their place."""
    if isinstance(x, dict):
        return {str(k): _plain(v, long) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v, long) for v in x]
    if isinstance(x, np.ndarray):
        if x.dtype.kind in "iub":  # exact already: skip the per-element walk
            if long is not None and x.ndim == 1 and len(x) >= LONG_LIST:
                long.append(x)
                return f"{_MARK}{len(long) - 1}"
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
