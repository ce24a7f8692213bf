"""Draco-compressed copies of plain glTF files, written as exporters write them.

:func:`compress` re-encodes every indexed triangle primitive of a GLB with DracoPy: its
POSITION, NORMAL, TEXCOORD_0, JOINTS_0 and WEIGHTS_0 go into one bufferView of Draco bytes
named by ``KHR_draco_mesh_compression``, their accessors lose their bufferView (count, type
and bounds stay), and the extension is required. The vertex order is kept, so what a
decoder returns lines up with the plain file's vertices.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import DracoPy
import numpy as np

from autoragdoll.pipeline import glb

EXTENSION = "KHR_draco_mesh_compression"
GENERIC = ("JOINTS_0", "WEIGHTS_0")
DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
          5126: np.float32}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
DRACO_POSITION, DRACO_NORMAL, DRACO_TEXCOORD, DRACO_GENERIC = 0, 1, 3, 4


def read_accessor(doc: dict[str, Any], blob: bytes, index: int) -> np.ndarray:
    """(count, width) values of a plain accessor of buffer 0 (strided or packed)."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(DTYPES[acc["componentType"]])
    width = WIDTH[acc["type"]]
    stride = view.get("byteStride", dtype.itemsize * width)
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    rows = np.ndarray((acc["count"], width), dtype, buffer=blob, offset=start,
                      strides=(stride, dtype.itemsize))
    return rows.copy()


def compress(data: bytes, *, compression_level: int = 7, quantization_bits: int = 14) -> bytes:
    """A GLB like ``data`` with every indexed triangle primitive Draco-compressed."""
    doc = json.loads(glb.json_chunk(data))
    blob = bytearray(glb.bin_chunk(data) or b"")
    out = copy.deepcopy(doc)
    for mesh in out.get("meshes", []):
        for prim in mesh["primitives"]:
            if prim.get("mode", 4) == 4 and "indices" in prim:
                _compress_primitive(doc, bytes(blob), out, prim, blob,
                                    compression_level, quantization_bits)
    for key in ("extensionsUsed", "extensionsRequired"):
        out[key] = sorted(set(out.get(key, [])) | {EXTENSION})
    out["buffers"][0]["byteLength"] = len(blob)
    return glb.pack(json.dumps(out).encode(), bytes(blob))


def _compress_primitive(doc: dict[str, Any], source: bytes, out: dict[str, Any],
                        prim: dict[str, Any], blob: bytearray, level: int, bits: int) -> None:
    attrs = prim["attributes"]
    faces = read_accessor(doc, source, prim["indices"]).reshape(-1, 3).astype(np.uint32)
    points = read_accessor(doc, source, attrs["POSITION"])
    extra: dict[str, Any] = {}
    if "NORMAL" in attrs:
        extra["normals"] = read_accessor(doc, source, attrs["NORMAL"]).astype(np.float64)
    if "TEXCOORD_0" in attrs:
        extra["tex_coord"] = read_accessor(doc, source, attrs["TEXCOORD_0"]).astype(np.float64)
    generic = {10 + k: read_accessor(doc, source, attrs[name])
               for k, name in enumerate(GENERIC) if name in attrs}
    payload = DracoPy.encode(points, faces, quantization_bits=bits, compression_level=level,
                             preserve_order=True, generic_attributes=generic or None, **extra)
    ids = _unique_ids(payload)
    names = {"POSITION": ids[DRACO_POSITION], **({"NORMAL": ids[DRACO_NORMAL]} if "normals" in extra
                                                 else {}),
             **({"TEXCOORD_0": ids[DRACO_TEXCOORD]} if "tex_coord" in extra else {}),
             **{name: 10 + k for k, name in enumerate(GENERIC) if name in attrs}}
    blob.extend(b"\0" * (-len(blob) % 4))
    out["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(payload)})
    blob.extend(payload)
    for index in [*(attrs[n] for n in names), prim["indices"]]:
        out["accessors"][index].pop("bufferView", None)
        out["accessors"][index].pop("byteOffset", None)
    prim.setdefault("extensions", {})[EXTENSION] = {
        "bufferView": len(out["bufferViews"]) - 1, "attributes": names}


def _unique_ids(payload: bytes) -> dict[int, int]:
    """Draco attribute type -> unique id of the first attribute of that type."""
    decoded = DracoPy.decode(payload)
    ids: dict[int, int] = {}
    for attribute in decoded.attributes:
        ids.setdefault(int(attribute["attribute_type"]), int(attribute["unique_id"]))
    return ids
