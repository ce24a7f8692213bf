"""Where a skinned glTF mesh stands at rest: placed by its skin, not by its node.

glTF ignores the transform of a node that carries a skinned mesh: the joints alone place it,
vertex ``v`` going to ``sum_k w_k J_k @ IBM_k @ v`` (``J_k`` joint k's world matrix,
``IBM_k`` its inverse bind matrix). At the bind pose every ``J_k @ IBM_k`` is one matrix,
the bind matrix, and every viewer draws the mesh there. A Blender export of a Mixamo
character puts its mesh under an armature node turned 90 degrees and scaled 0.01: placed
by that node, as trimesh places it, the figure lies on its back at 1/100 of its size.

:func:`bind_matrix` is that matrix for one skin: the skin's root joint's ``J @ IBM`` (when
the file's rest pose moved some joints off the bind pose, the root's is the whole
figure's). :func:`skinned_placements` gives, for each scene-graph frame that holds a
skinned mesh's geometry, the world matrix to place that geometry by.
"""

from __future__ import annotations

import struct
from typing import Any, TypeGuard

import numpy as np
import trimesh
from numpy.typing import NDArray

from autoragdoll.pipeline import glb

FLOAT = 5126  # glTF componentType of float32
MAT4_FLOATS = 16
# A node matrix within this share of the bind matrix's size is the same placement.
SAME_PLACEMENT_REL = 1e-5


def bind_matrix(header: dict[str, Any], data: bytes, fmt: str,
                skin: int) -> NDArray[np.float64] | None:
    """(4, 4) world matrix of skin ``skin``'s mesh at its bind pose; None when the skin
    cannot be read (no joints, a bad accessor)."""
    skins = _list(header.get("skins"))
    entry = skins[skin] if 0 <= skin < len(skins) else None
    if not isinstance(entry, dict):
        return None
    joints = [j for j in _list(entry.get("joints")) if _is_index(j)]
    nodes = _list(header.get("nodes"))
    if not joints or any(j >= len(nodes) for j in joints):
        return None
    ibm = _inverse_binds(header, data, fmt, entry, len(joints))
    if ibm is None:
        return None
    world = node_worlds(header)
    parent = _parents(nodes)
    inside = set(joints)
    root = next((k for k, j in enumerate(joints) if parent.get(j) not in inside), 0)
    matrix = world[joints[root]] @ ibm[root]
    return matrix if np.all(np.isfinite(matrix)) else None


def skinned_placements(header: dict[str, Any], data: bytes, fmt: str,
                       scene: trimesh.Scene) -> dict[str, NDArray[np.float64]]:
    """Geometry frame name -> world matrix, for the frames of skinned meshes in ``scene``
    (trimesh's parse of the same file) whose skin has a bind matrix."""
    nodes = _list(header.get("nodes"))
    binds: dict[int, NDArray[np.float64]] = {}
    for i, node in enumerate(nodes):
        if isinstance(node, dict) and _is_index(node.get("skin")) and "mesh" in node:
            matrix = bind_matrix(header, data, fmt, node["skin"])
            if matrix is not None:
                binds[i] = matrix
    if not binds:
        return {}
    return {frame: binds[k] for frame, k in _frame_nodes(nodes, scene)
            if k in binds and not _same_placement(binds[k], scene.graph[frame][0])}


def skinned_frames(header: dict[str, Any], scene: trimesh.Scene) -> set[str]:
    """Frames of ``scene`` (trimesh's parse of the same file) that draw a skinned mesh."""
    nodes = _list(header.get("nodes"))
    skinned = {i for i, n in enumerate(nodes)
               if isinstance(n, dict) and _is_index(n.get("skin")) and "mesh" in n}
    if not skinned:
        return set()
    return {frame for frame, k in _frame_nodes(nodes, scene) if k in skinned}


def attached_frames(header: dict[str, Any], scene: trimesh.Scene) -> set[str]:
    """Frames of ``scene`` (trimesh's parse of the same file) that draw an unskinned mesh
    hanging from a skin's joint (the joint node itself or one below it), in a file with a
    skinned mesh: a helmet, a sword or a shield the artist attached rigidly to a bone. They
    ride on the body; they are not the body."""
    nodes = _list(header.get("nodes"))
    skins = _list(header.get("skins"))
    if not any(isinstance(n, dict) and _is_index(n.get("skin")) and "mesh" in n for n in nodes):
        return set()
    joints = {int(j) for s in skins if isinstance(s, dict) for j in _list(s.get("joints"))
              if _is_index(j) and j < len(nodes)}
    parent = _parents(nodes)

    def on_joint(i: int) -> bool:
        seen = 0
        while seen <= len(nodes):
            if i in joints:
                return True
            if i not in parent:
                return False
            i, seen = parent[i], seen + 1
        return False

    props = {i for i, n in enumerate(nodes) if isinstance(n, dict) and "mesh" in n
             and not _is_index(n.get("skin")) and on_joint(i)}
    return {frame for frame, k in _frame_nodes(nodes, scene) if k in props}


def _frame_nodes(nodes: list[Any], scene: trimesh.Scene) -> list[tuple[str, int | None]]:
    """Each geometry frame of ``scene`` (trimesh's parse of the file) with the glTF node
    index that draws it (None when there is none)."""
    index = _frame_indices(nodes)
    parents = scene.graph.transforms.parents
    out: list[tuple[str, int | None]] = []
    for frame in scene.graph.nodes_geometry:
        k = index.get(frame)
        if k is None:  # a primitive's own frame under a mesh node of several primitives
            k = index.get(str(parents.get(frame)))
        out.append((str(frame), k))
    return out


def _same_placement(bind: NDArray[np.float64], node: Any) -> bool:
    """True when the node's own world matrix is the bind matrix to float32 precision (the
    inverse bind matrices' own), as in most exports: the node's is then kept."""
    node = np.asarray(node, np.float64)
    scale = max(float(np.abs(node[:3, :3]).max()), float(np.abs(bind[:3, :3]).max()))
    linear = np.abs(node[:3, :3] - bind[:3, :3]).max() <= SAME_PLACEMENT_REL * scale
    reach = max(float(np.abs(node[:3, 3]).max()), scale)
    return bool(linear and np.abs(node[:3, 3] - bind[:3, 3]).max() <= SAME_PLACEMENT_REL * reach)


def node_worlds(header: dict[str, Any]) -> dict[int, NDArray[np.float64]]:
    """glTF node index -> (4, 4) world matrix at the file's rest pose (nodes reached from
    no root are placed by their own chain of parents)."""
    nodes = _list(header.get("nodes"))
    parent = _parents(nodes)
    world: dict[int, NDArray[np.float64]] = {}
    for i in range(len(nodes)):
        chain = [i]
        while chain[-1] in parent and chain[-1] not in world and len(chain) <= len(nodes):
            chain.append(parent[chain[-1]])
        top = chain.pop()
        acc = world.get(top, _local(nodes[top]))
        world[top] = acc
        for j in reversed(chain):
            acc = acc @ _local(nodes[j])
            world[j] = acc
    return world


def _frame_indices(nodes: list[Any]) -> dict[str, int]:
    """trimesh's frame name of each glTF node (its name made unique, or its index)."""
    names: dict[str, int] = {}
    counts: dict[str | None, int] = {}
    for i, node in enumerate(nodes):
        name = node.get("name", str(i)) if isinstance(node, dict) else str(i)
        names[trimesh.util.unique_name(str(name), names, counts=counts)] = i
    return names


def _parents(nodes: list[Any]) -> dict[int, int]:
    return {c: i for i, n in enumerate(nodes) if isinstance(n, dict)
            for c in _list(n.get("children")) if _is_index(c) and c < len(nodes)}


def _local(node: Any) -> NDArray[np.float64]:
    """(4, 4) local matrix of a glTF node: ``matrix`` (column-major) or T @ R @ S."""
    if not isinstance(node, dict):
        return np.eye(4)
    if isinstance(node.get("matrix"), list) and len(node["matrix"]) == MAT4_FLOATS:
        return np.array(node["matrix"], np.float64).reshape(4, 4).T
    x, y, z, w = _floats(node.get("rotation"), (0.0, 0.0, 0.0, 1.0))
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = rot * np.array(_floats(node.get("scale"), (1.0, 1.0, 1.0)))
    m[:3, 3] = _floats(node.get("translation"), (0.0, 0.0, 0.0))
    return m


def _floats(value: Any, default: tuple[float, ...]) -> tuple[float, ...]:
    if isinstance(value, list) and len(value) == len(default) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return tuple(float(v) for v in value)
    return default


def _inverse_binds(header: dict[str, Any], data: bytes, fmt: str, skin: dict[str, Any],
                   count: int) -> NDArray[np.float64] | None:
    """(count, 4, 4) inverse bind matrices of a skin (identity when it names none)."""
    i = skin.get("inverseBindMatrices")
    if i is None:
        return np.tile(np.eye(4), (count, 1, 1))
    accessors = _list(header.get("accessors"))
    acc = accessors[i] if _is_index(i) and i < len(accessors) else None
    if not isinstance(acc, dict) or acc.get("componentType") != FLOAT or acc.get("type") != "MAT4":
        return None
    views = _list(header.get("bufferViews"))
    v = acc.get("bufferView")
    view = views[v] if _is_index(v) and v < len(views) else None
    if not isinstance(view, dict) or not _is_index(view.get("buffer")):
        return None
    blob = glb.buffer_data(header, data, fmt, view["buffer"])
    offset, length = _field(view, "byteOffset", 0), _field(view, "byteLength", 0)
    inner, stride = _field(acc, "byteOffset", 0), _field(view, "byteStride", 4 * MAT4_FLOATS)
    start = offset + inner
    end = start + stride * (count - 1) + 4 * MAT4_FLOATS
    if (blob is None or min(offset, length, inner) < 0 or stride < 4 * MAT4_FLOATS
            or _field(acc, "count", 0) < count or end > min(len(blob), offset + length)):
        return None
    rows = [struct.unpack_from(f"<{MAT4_FLOATS}f", blob, start + k * stride) for k in range(count)]
    return np.array(rows, np.float64).reshape(count, 4, 4).transpose(0, 2, 1)


def _list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else []


def _field(entry: dict[str, Any], key: str, default: int) -> int:
    """A non-negative integer field, ``default`` when absent, -1 when it is no such integer."""
    value = entry.get(key, default)
    return int(value) if _is_index(value) else -1


def _is_index(value: Any) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0
