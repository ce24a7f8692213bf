"""Plain glTF geometry from Draco-compressed primitives (``KHR_draco_mesh_compression``).

A primitive with the extension keeps its geometry in one bufferView of Draco bytes; its
accessors declare type and count but hold no data. :func:`decompress` decodes each such
primitive with DracoPy (Google's Draco decoder), writes the decoded attributes and indices
as new plain accessors, and drops the extension, so every later reader (trimesh, the bind
pose, the reference skin) sees an ordinary glTF. A GLB stays a GLB, its BIN chunk extended;
a .gltf gains one base64 ``data:`` buffer. Files without the extension pass through as they
are.
"""

from __future__ import annotations

import base64
import copy
import importlib.util
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from autoragdoll.pipeline import glb
from autoragdoll.pipeline.errors import MeshTooLarge, UnreadableMesh, UnsupportedExtension

EXTENSION = "KHR_draco_mesh_compression"
STAGE = "mesh_loading"
# glTF componentType -> numpy dtype of the accessors a decoded attribute may fill.
_DTYPES: dict[int, type[np.generic]] = {
    5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
    5126: np.float32,
}
_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_UINT32 = 5125
# Draco bitstream header: magic, version (2 bytes), encoder type, method, flags (2 bytes).
_MAGIC = b"DRACO"
_HEADER_BYTES = 11
_TRIANGULAR_MESH = 1
_SEQUENTIAL, _EDGEBREAKER = 0, 1
_METADATA_FLAG = 0x8000
# Largest quantization step (share of a primitive's size) used to weld seams: 8-bit
# positions, coarser than any exporter's default (gltf-pipeline 11, gltf-transform 14 bits).
MAX_RELATIVE_STEP = 1.0 / 255.0
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass(frozen=True, slots=True)
class _Block:
    """Decoded bytes bound for the new buffer, and the accessor that will read them."""

    data: bytes
    accessor: dict[str, Any]
    target: int


def available() -> bool:
    """True when the Draco decoder (DracoPy) is installed (found, not imported)."""
    return importlib.util.find_spec("DracoPy") is not None


def uses_draco(header: dict[str, Any]) -> bool:
    """True when some mesh primitive carries ``KHR_draco_mesh_compression``."""
    return any(_draco_ext(p) is not None for p in _primitives(header))


def check_payloads(header: dict[str, Any], data: bytes, fmt: str, *, max_vertices: int,
                   max_faces: int, stage: str = STAGE) -> None:
    """Refuse, before decoding, Draco primitives whose payload is not a Draco mesh
    (UnreadableMesh) or whose bitstream header declares more than ``max_faces`` faces or
    ``max_vertices`` vertices (MeshTooLarge). Reads only each payload's first bytes."""
    for n, prim in enumerate(p for p in _primitives(header) if _draco_ext(p) is not None):
        what = f"Draco primitive {n}"
        view = (_draco_ext(prim) or {}).get("bufferView")
        counts = declared_counts(_view_bytes(header, data, fmt, view, what, stage), what, stage)
        if counts is None:
            continue
        verts, faces = counts
        if faces > max_faces:
            raise MeshTooLarge(f"{what} declares {faces} faces, limit is max_faces = "
                               f"{max_faces}", stage=stage)
        if verts > max_vertices:
            raise MeshTooLarge(f"{what} declares {verts} vertices, more than the limit "
                               f"({max_vertices})", stage=stage)


def declared_counts(payload: bytes, what: str = "Draco data",
                    stage: str = STAGE) -> tuple[int, int] | None:
    """(vertices, faces) a Draco mesh bitstream declares in its connectivity header; None
    for layouts this reader does not know (bitstreams before 2.2, metadata first), which
    are then only checked after decoding. UnreadableMesh when it is no Draco mesh."""
    if len(payload) < _HEADER_BYTES or payload[:len(_MAGIC)] != _MAGIC:
        raise UnreadableMesh(f"{what} does not start with a Draco header", stage=stage)
    major, minor, encoder, method = payload[5], payload[6], payload[7], payload[8]
    flags = int.from_bytes(payload[9:11], "little")
    if encoder != _TRIANGULAR_MESH:
        raise UnreadableMesh(f"{what} is a Draco point cloud, not a mesh", stage=stage)
    if (major, minor) < (2, 2) or flags & _METADATA_FLAG or method not in (0, 1):
        return None
    at = _HEADER_BYTES + (1 if method == _EDGEBREAKER else 0)  # edgebreaker: traversal type
    first, at = _varint(payload, at, what, stage)
    second, _ = _varint(payload, at, what, stage)
    return (second, first) if method == _SEQUENTIAL else (first, second)


def _varint(payload: bytes, at: int, what: str, stage: str) -> tuple[int, int]:
    """The unsigned LEB128 integer at ``at`` and the offset after it."""
    value = 0
    for shift in range(0, 35, 7):
        if at >= len(payload):
            break
        byte = payload[at]
        value |= (byte & 0x7F) << shift
        at += 1
        if not byte & 0x80:
            return value, at
    raise UnreadableMesh(f"{what}'s Draco header is cut short", stage=stage)


def decompress(data: bytes, fmt: str, header: dict[str, Any], *,
               max_elements: int) -> tuple[bytes, dict[str, Any], float]:
    """``(data, header, quantum)`` with every Draco primitive decoded into plain accessors;
    ``quantum`` is the position quantization step as a share of a primitive's size (the
    smallest primitive estimate, since a sparse primitive's gaps overstate the step the
    exporter used for all; 0 when nothing was decoded).

    Raises UnsupportedExtension when DracoPy is missing, UnreadableMesh for a payload that
    does not decode or does not match its accessors, and MeshTooLarge for one that decodes
    to more than ``max_elements`` vertices or faces.
    """
    if not uses_draco(header):
        return data, header, 0.0
    decoder = _decoder()
    out = copy.deepcopy(header)
    accessors: list[Any] = out.setdefault("accessors", [])
    views: list[Any] = out.setdefault("bufferViews", [])
    buffers: list[Any] = out.setdefault("buffers", [])
    in_bin = fmt == "glb" and bool(buffers) and isinstance(buffers[0], dict) \
        and buffers[0].get("uri") is None
    target = 0 if in_bin else len(buffers)
    blob = bytearray(glb.buffer_data(header, data, fmt, 0) or b"") if in_bin else bytearray()
    steps: list[float] = []
    for n, prim in enumerate(p for p in _primitives(out) if _draco_ext(p) is not None):
        blocks, step = _decode_primitive(decoder, header, data, fmt, prim, n, max_elements)
        steps.extend([step] if step > 0.0 else [])
        for block, slot in blocks:
            blob.extend(b"\0" * (-len(blob) % glb.ALIGN))
            views.append({"buffer": target, "byteOffset": len(blob), "byteLength": len(block.data),
                          "target": block.target})
            blob.extend(block.data)
            accessors.append({**block.accessor, "bufferView": len(views) - 1})
            slot(len(accessors) - 1)
    _drop_extension(out)
    packed, out = _pack(out, bytes(blob), fmt, in_bin)
    return packed, out, min(steps, default=0.0)


def _decoder() -> Any:
    """The DracoPy module; UnsupportedExtension when it is not installed."""
    try:
        import DracoPy
    except ImportError as exc:
        raise UnsupportedExtension(
            f"the glTF needs {EXTENSION} (compressed geometry) and the Draco decoder "
            "(DracoPy) is not installed on this platform; install DracoPy or export the file "
            "without mesh compression", stage=STAGE) from exc
    return DracoPy


def _primitives(header: dict[str, Any]) -> list[dict[str, Any]]:
    meshes = header.get("meshes")
    found: list[dict[str, Any]] = []
    for mesh in meshes if isinstance(meshes, list) else []:
        prims = mesh.get("primitives") if isinstance(mesh, dict) else None
        found.extend(p for p in (prims if isinstance(prims, list) else []) if isinstance(p, dict))
    return found


def _draco_ext(prim: dict[str, Any]) -> dict[str, Any] | None:
    ext = prim.get("extensions")
    value = ext.get(EXTENSION) if isinstance(ext, dict) else None
    return value if isinstance(value, dict) else None


def _decode_primitive(decoder: Any, header: dict[str, Any], data: bytes, fmt: str,
                      prim: dict[str, Any], n: int,
                      max_elements: int) -> tuple[list[tuple[_Block, Any]], float]:
    """The decoded blocks of one primitive, each with a setter that points the primitive's
    attribute (or indices) at the accessor written for it, and its positions' relative
    quantization step."""
    ext = _draco_ext(prim) or {}
    what = f"Draco primitive {n}"
    decoded = _decode(decoder, _view_bytes(header, data, fmt, ext.get("bufferView"), what), what)
    faces = getattr(decoded, "faces", None)
    blocks: list[tuple[_Block, Any]] = []
    count, step = -1, 0.0
    found = ext.get("attributes")
    names: dict[str, Any] = found if isinstance(found, dict) else {}
    attributes = prim.setdefault("attributes", {})
    for name, uid in names.items():
        values = _attribute(decoded, uid, f"{what}'s {name}")
        count = values.shape[0] if count < 0 else count
        if values.shape[0] != count:
            raise UnreadableMesh(f"{what}'s attributes disagree on the vertex count", stage=STAGE)
        acc = _accessor(header, attributes.get(name), f"{what}'s {name}")
        if name == "POSITION":
            step = relative_step(values)
        blocks.append((_attribute_block(values, acc, f"{what}'s {name}"),
                       _setter(attributes, name)))
    if count > max_elements:
        raise MeshTooLarge(f"{what} decodes to {count} vertices, more than the limit "
                           f"({max_elements})", stage=STAGE)
    if faces is not None and prim.get("indices") is not None:
        blocks.append((_index_block(np.asarray(faces), count, max_elements, what),
                       _setter(prim, "indices")))
    _fit_targets(header, prim, count)
    return blocks, step


def relative_step(points: NDArray[Any]) -> float:
    """The quantization step of (k, 3) dequantized positions as a share of their largest
    extent: the smallest gap between distinct coordinates on any axis (Draco quantizes all
    axes on one grid), at most MAX_RELATIVE_STEP."""
    values = np.asarray(points, np.float64)
    size = float(np.ptp(values, axis=0).max()) if len(values) > 1 else 0.0
    if size <= 0.0:
        return 0.0
    gaps = [np.diff(np.unique(values[:, k])) for k in range(values.shape[1])]
    positive = np.concatenate([g[g > 0.0] for g in gaps])
    step = float(positive.min()) / size if len(positive) else MAX_RELATIVE_STEP
    return min(step, MAX_RELATIVE_STEP)


def _decode(decoder: Any, payload: bytes, what: str) -> Any:
    try:
        return decoder.decode(payload)
    except Exception as exc:  # DracoPy raises its own and ValueError on bad bytes
        raise UnreadableMesh(f"{what} is not valid Draco data ({type(exc).__name__})",
                             stage=STAGE) from exc


def _view_bytes(header: dict[str, Any], data: bytes, fmt: str, index: Any, what: str,
                stage: str = STAGE) -> bytes:
    """The bytes of bufferView ``index``; UnreadableMesh when it is missing or overruns."""
    views = header.get("bufferViews")
    view = views[index] if isinstance(views, list) and _is_index(index) and index < len(views) \
        else None
    if not isinstance(view, dict) or not _is_index(view.get("buffer")):
        raise UnreadableMesh(f"{what} names no readable bufferView", stage=stage)
    blob = glb.buffer_data(header, data, fmt, view["buffer"])
    start = view.get("byteOffset", 0)
    length = view.get("byteLength", 0)
    if blob is None or not _is_index(start) or not _is_index(length) or start + length > len(blob):
        raise UnreadableMesh(f"{what}'s bufferView lies outside its buffer", stage=stage)
    return blob[start:start + length]


def _attribute(decoded: Any, uid: Any, what: str) -> NDArray[Any]:
    """(k, c) values of the decoded attribute with Draco unique id ``uid``."""
    found = decoded.get_attribute_by_unique_id(uid) if _is_index(uid) else None
    values = found.get("data") if isinstance(found, dict) else None
    if values is None:
        raise UnreadableMesh(f"{what} (Draco attribute {uid!r}) is not in the payload",
                             stage=STAGE)
    array = np.asarray(values)
    return array.reshape(len(array), -1)


def _accessor(header: dict[str, Any], index: Any, what: str) -> dict[str, Any]:
    accessors = header.get("accessors")
    acc = accessors[index] if isinstance(accessors, list) and _is_index(index) \
        and index < len(accessors) else None
    if not isinstance(acc, dict) or acc.get("componentType") not in _DTYPES \
            or acc.get("type") not in _COMPONENTS:
        raise UnreadableMesh(f"{what} has no usable accessor", stage=STAGE)
    return acc


def _attribute_block(values: NDArray[Any], acc: dict[str, Any], what: str) -> _Block:
    """The decoded values as the accessor's own component type, and the accessor to read
    them (POSITION's bounds recomputed, as glTF requires)."""
    width = _COMPONENTS[str(acc["type"])]
    if values.shape[1] != width:
        raise UnreadableMesh(f"{what} decodes to {values.shape[1]} components, its accessor "
                             f"declares {width}", stage=STAGE)
    typed = np.ascontiguousarray(values.astype(_DTYPES[int(acc["componentType"])]))
    accessor: dict[str, Any] = {"componentType": acc["componentType"], "type": acc["type"],
                                "count": len(typed)}
    if acc.get("normalized") is True:
        accessor["normalized"] = True
    if len(typed) and typed.dtype == np.float32:
        if not np.all(np.isfinite(typed)):
            raise UnreadableMesh(f"{what} decodes to non-finite values", stage=STAGE)
        accessor["min"] = typed.min(axis=0).astype(float).tolist()
        accessor["max"] = typed.max(axis=0).astype(float).tolist()
    return _Block(typed.tobytes(), accessor, _ARRAY_BUFFER)


def _index_block(faces: NDArray[Any], count: int, max_elements: int, what: str) -> _Block:
    """The decoded triangles as a uint32 index accessor."""
    flat = np.ascontiguousarray(faces.reshape(-1), dtype=np.uint32)
    if len(flat) > 3 * max_elements:
        raise MeshTooLarge(f"{what} decodes to {len(flat) // 3} faces, more than the limit "
                           f"({max_elements})", stage=STAGE)
    if len(flat) and int(flat.max()) >= max(count, 0):
        raise UnreadableMesh(f"{what}'s faces index past its {count} vertices", stage=STAGE)
    return _Block(flat.tobytes(), {"componentType": _UINT32, "type": "SCALAR",
                                   "count": len(flat)}, _ELEMENT_ARRAY_BUFFER)


def _fit_targets(header: dict[str, Any], prim: dict[str, Any], count: int) -> None:
    """Drop morph targets whose vertex count no longer matches the decoded geometry."""
    targets = prim.get("targets")
    accessors = header.get("accessors")
    if not isinstance(targets, list) or not isinstance(accessors, list):
        return
    for target in targets:
        for index in (target.values() if isinstance(target, dict) else []):
            acc = accessors[index] if _is_index(index) and index < len(accessors) else None
            if not isinstance(acc, dict) or acc.get("count") != count:
                del prim["targets"]
                return


def _setter(owner: dict[str, Any], key: str) -> Any:
    def assign(index: int) -> None:
        owner[key] = index
    return assign


def _drop_extension(header: dict[str, Any]) -> None:
    """Remove the extension from every primitive and from the file's extension lists."""
    for prim in _primitives(header):
        ext = prim.get("extensions")
        if isinstance(ext, dict) and EXTENSION in ext:
            del ext[EXTENSION]
            if not ext:
                del prim["extensions"]
    for key in ("extensionsUsed", "extensionsRequired"):
        names = header.get(key)
        if isinstance(names, list):
            kept = [e for e in names if e != EXTENSION]
            if kept:
                header[key] = kept
            else:
                del header[key]


def _pack(header: dict[str, Any], blob: bytes, fmt: str,
          in_bin: bool) -> tuple[bytes, dict[str, Any]]:
    """The file re-encoded: a GLB with ``blob`` as its BIN chunk (buffer 0), or with
    ``blob`` as a new base64 buffer (a .gltf, or a GLB whose buffers are all URIs)."""
    buffers = header["buffers"]
    if in_bin:
        buffers[0]["byteLength"] = len(blob)
    else:
        buffers.append({"byteLength": len(blob),
                        "uri": "data:application/octet-stream;base64,"
                               + base64.b64encode(blob).decode("ascii")})
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    if fmt != "glb":
        return text, header
    return (glb.pack(text, blob) if in_bin else glb.pack_json(text)), header


def _is_index(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0
