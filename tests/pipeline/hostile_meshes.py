"""Hostile upload bytes from the issue-10 probe, built cheaply (no mesh library): each is a
file a client may send, and each must end in a typed error, never a crash or a 5xx.

``HOSTILE`` maps a name to (builder, expected problem code).
"""

from __future__ import annotations

import base64
import functools
import json
import struct
from collections.abc import Callable

import numpy as np

from autoragdoll.pipeline import glb

TRIANGLE = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
TETRA_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def gltf_doc(*, count: int = 3, extensions_required: list[str] | None = None,
             byte_length: int | None = None) -> tuple[dict, bytes]:
    """A one-triangle glTF document and its binary buffer; ``count`` is what the POSITION
    accessor claims, ``byte_length`` what the buffer claims."""
    blob = TRIANGLE.tobytes()
    doc: dict = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}], "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 0]}],
        "bufferViews": [{"buffer": 0, "byteLength": len(blob)}],
        "buffers": [{"byteLength": len(blob) if byte_length is None else byte_length}],
    }
    if extensions_required:
        doc["extensionsUsed"] = list(extensions_required)
        doc["extensionsRequired"] = list(extensions_required)
    return doc, blob


def as_glb(doc: dict, blob: bytes) -> bytes:
    return glb.pack(json.dumps(doc).encode(), blob)


def as_gltf(doc: dict, blob: bytes) -> bytes:
    doc = json.loads(json.dumps(doc))
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    return json.dumps(doc).encode()


def accessor_claims_1e9() -> bytes:
    return as_glb(*gltf_doc(count=10**9))


def glb_lying_bin_chunk() -> bytes:
    """A GLB whose BIN chunk header declares far more bytes than the file holds (the file's
    own total length is patched to match, so only the chunk lies)."""
    data = bytearray(as_glb(*gltf_doc()))
    (json_len,) = struct.unpack_from("<I", data, glb.HEADER_BYTES)
    bin_at = glb.HEADER_BYTES + glb.CHUNK_HEADER_BYTES + json_len
    struct.pack_into("<I", data, bin_at, 1 << 30)
    return bytes(data)


def glb_lying_json_chunk() -> bytes:
    data = bytearray(as_glb(*gltf_doc()))
    struct.pack_into("<I", data, glb.HEADER_BYTES, 1 << 30)
    return bytes(data)


def glb_buffer_longer_than_bin() -> bytes:
    return as_glb(*gltf_doc(byte_length=1 << 30))


def draco_garbage() -> bytes:
    """A primitive whose Draco payload is random bytes (no Draco header)."""
    doc, blob = gltf_doc(extensions_required=["KHR_draco_mesh_compression"])
    payload = np.random.default_rng(7).integers(0, 256, 64, dtype=np.uint8).tobytes()
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(payload)})
    doc["buffers"][0]["byteLength"] = len(blob) + len(payload)
    doc["meshes"][0]["primitives"][0]["extensions"] = {
        "KHR_draco_mesh_compression": {"bufferView": 1, "attributes": {"POSITION": 0}}}
    del doc["accessors"][0]["bufferView"]
    return as_glb(doc, blob + payload)


def meshopt_required() -> bytes:
    return as_gltf(*gltf_doc(extensions_required=["EXT_meshopt_compression"]))


def deep_gltf(depth: int = 100_000) -> bytes:
    return ('{"asset":{"version":"2.0"},"x":' + "[" * depth + "]" * depth + "}").encode()


def huge_data_uri_gltf(megabytes: int) -> bytes:
    """A glTF whose one buffer is a ``megabytes`` MB base64 data: URI of zeros, holding a
    single triangle at its start."""
    doc, blob = gltf_doc()
    payload = blob + bytes(megabytes * 1024 * 1024 * 3 // 4)
    doc["buffers"][0]["byteLength"] = len(payload)
    doc["buffers"][0]["uri"] = ("data:application/octet-stream;base64,"
                                + base64.b64encode(payload).decode())
    return json.dumps(doc).encode()


@functools.cache
def obj_16m_faces() -> bytes:
    """128 MB of ``f 1 2 3`` lines (16M faces on three vertices)."""
    return b"v 0 0 0\nv 1 0 0\nv 0 1 0\n" + b"f 1 2 3\n" * 16_000_000


def fan_on_one_vertex(faces: int = 5_000_000) -> bytes:
    """``faces`` triangles all sharing vertex 1 (a 5M-face fan), as OBJ."""
    head = b"v 0 0 0\n" + b"".join(b"v %d 1 0\n" % i for i in range(3))
    return head + b"f 1 2 3\n" * faces


def disconnected_triangles_stl(count: int = 2_000_000) -> bytes:
    """``count`` separate triangles as binary STL (100 MB for 2M)."""
    record = np.zeros(count, dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    record["v"] = TRIANGLE[None] + np.arange(count, dtype=np.float32)[:, None, None] * 2.0
    return b"\0" * 80 + struct.pack("<I", count) + record.tobytes()


def obj_coordinates_1e150() -> bytes:
    return TETRA_OBJ.replace(b"v 0 0 1", b"v 0 0 1e150")


def latin1_comment(fmt: str) -> bytes:
    """A valid tetrahedron whose comment is Latin-1 ("café"), not UTF-8."""
    comment = b"# caf\xe9\n"
    if fmt == "obj":
        return comment + TETRA_OBJ
    if fmt == "off":
        return (b"OFF\n" + comment + b"4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
                b"3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
    if fmt == "stl":
        facets = b"".join(
            b"facet normal 0 0 0\nouter loop\n" + b"".join(b"vertex %g %g %g\n" % tuple(p) for p in tri)
            + b"endloop\nendfacet\n"
            for tri in ([(0, 0, 0), (0, 1, 0), (1, 0, 0)], [(0, 0, 0), (1, 0, 0), (0, 0, 1)],
                        [(0, 0, 0), (0, 0, 1), (0, 1, 0)], [(1, 0, 0), (0, 1, 0), (0, 0, 1)]))
        return b"solid caf\xe9\n" + facets + b"endsolid caf\xe9\n"
    raise ValueError(fmt)


# name -> (builder, file name, expected problem code)
HOSTILE: dict[str, tuple[Callable[[], bytes], str, str]] = {
    "accessor-1e9": (accessor_claims_1e9, "a.glb", "mesh-too-large"),
    "glb-lying-bin-chunk": (glb_lying_bin_chunk, "a.glb", "unreadable-mesh"),
    "glb-lying-json-chunk": (glb_lying_json_chunk, "a.glb", "unreadable-mesh"),
    "glb-buffer-past-bin": (glb_buffer_longer_than_bin, "a.glb", "unreadable-mesh"),
    "draco-garbage": (draco_garbage, "a.glb", "unreadable-mesh"),
    "meshopt-required": (meshopt_required, "a.gltf", "unsupported-extension"),
    "deep-json-gltf": (deep_gltf, "a.gltf", "unreadable-mesh"),
    "5m-faces-on-one-vertex": (fan_on_one_vertex, "a.obj", "mesh-too-large"),
    "2m-disconnected-triangles": (disconnected_triangles_stl, "a.stl", "mesh-too-large"),
    "obj-16m-face-lines": (obj_16m_faces, "a.obj", "mesh-too-large"),
}
