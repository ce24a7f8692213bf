"""The glTF container: GLB layout, reading the JSON header, and the self-containment check.

One check serves the service's upload validation and the pipeline's mesh loading: a GLB
must be as long as its header declares and start with a complete JSON chunk; every buffer
and image must be inside the upload (the GLB's BIN chunk or a base64 ``data:`` URI).
"""

from __future__ import annotations

import base64
import json
import struct
from typing import Any

from autoragdoll.pipeline.errors import ExternalReference, UnreadableMesh

# GLB layout (glTF 2.0 spec, section 4.4): a 12-byte header (magic, version, total length),
# then chunks, each an 8-byte header (length, type) and its data, 4-byte aligned.
MAGIC_BYTES = b"glTF"
GLB_MAGIC = 0x46546C67  # MAGIC_BYTES read little-endian
GLB_VERSION = 2
HEADER_BYTES = 12
CHUNK_HEADER_BYTES = 8
CHUNK_JSON, CHUNK_BIN = 0x4E4F534A, 0x004E4942
ALIGN = 4
# Longest part of a URI or parser message quoted in an error.
MAX_QUOTE_CHARS = 200
DATA_URI = "data:"


def pack(json_chunk: bytes, bin_chunk: bytes | bytearray) -> bytes:
    """A GLB of a JSON chunk (space padded) and a BIN chunk (zero padded)."""
    text = json_chunk + b" " * (-len(json_chunk) % ALIGN)
    pad = -len(bin_chunk) % ALIGN
    blob = bin_chunk + b"\0" * pad if pad else bin_chunk  # no copy of an aligned chunk
    total = HEADER_BYTES + CHUNK_HEADER_BYTES + len(text) + CHUNK_HEADER_BYTES + len(blob)
    return b"".join([
        struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
        struct.pack("<II", len(text), CHUNK_JSON), text,
        struct.pack("<II", len(blob), CHUNK_BIN), blob,
    ])


def pack_json(json_chunk: bytes) -> bytes:
    """A GLB of a JSON chunk alone (every buffer a URI)."""
    text = json_chunk + b" " * (-len(json_chunk) % ALIGN)
    total = HEADER_BYTES + CHUNK_HEADER_BYTES + len(text)
    return b"".join([struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
                     struct.pack("<II", len(text), CHUNK_JSON), text])


def json_chunk(data: bytes) -> bytes:
    """The JSON chunk of a GLB; ValueError unless the GLB is complete as declared."""
    if len(data) < HEADER_BYTES + CHUNK_HEADER_BYTES:
        raise ValueError(f"GLB too short for its header ({len(data)} bytes)")
    magic, _, declared = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise ValueError("missing glTF magic")
    if declared != len(data):
        raise ValueError(f"GLB header declares {declared} bytes but the data has {len(data)} "
                         "(truncated or padded)")
    length, kind = struct.unpack_from("<II", data, HEADER_BYTES)
    start = HEADER_BYTES + CHUNK_HEADER_BYTES
    if kind != CHUNK_JSON or start + length > len(data):
        raise ValueError("first GLB chunk is not a complete JSON chunk")
    return data[start:start + length]


def read_json(data: bytes, fmt: str = "glb", *, stage: str = "mesh_loading") -> dict[str, Any]:
    """The JSON document of a .gltf or a .glb; UnreadableMesh when it cannot be read."""
    try:
        if fmt == "gltf":
            value = json.loads(data.decode("utf-8-sig"))
        else:
            value = json.loads(json_chunk(data).decode("utf-8"))
    except RecursionError as exc:  # JSON nested thousands deep
        raise UnreadableMesh(f"the {fmt} header's JSON is nested too deeply", stage=stage) from exc
    except (ValueError, UnicodeDecodeError) as exc:
        message = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:MAX_QUOTE_CHARS]
        raise UnreadableMesh(f"cannot read the {fmt} header: {message}", stage=stage) from exc
    if not isinstance(value, dict):
        raise UnreadableMesh(f"{fmt} header is not a JSON object", stage=stage)
    return value


def check_self_contained(data: bytes, fmt: str, *, stage: str = "mesh_loading") -> None:
    """Refuse a glTF/GLB that is incomplete or refers to anything outside itself.

    UnreadableMesh for a GLB whose length disagrees with its header or a ``data:`` URI that
    is not base64; ExternalReference for any buffer or image URI that is no ``data:`` URI
    (``file:``, ``http:``, relative and absolute paths).
    """
    header = read_json(data, fmt, stage=stage)
    for kind in ("buffers", "images"):
        entries = header.get(kind, [])
        for i, entry in enumerate(entries if isinstance(entries, list) else []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if uri is None:
                continue
            what = f"glTF {kind[:-1]} {i}"
            if not (isinstance(uri, str) and uri.startswith(DATA_URI)):
                raise ExternalReference(
                    f"{what} refers to external URI {str(uri)[:MAX_QUOTE_CHARS]!r}; only "
                    "self-contained files (GLB or data: URIs) are accepted", stage=stage)
            if "base64," not in uri:
                raise UnreadableMesh(f"{what} has a data: URI that is not base64", stage=stage)


def buffer_data(header: dict[str, Any], data: bytes, fmt: str, i: int) -> bytes | None:
    """The bytes of glTF buffer ``i``: the GLB's BIN chunk or a base64 ``data:`` URI; None
    when it has neither."""
    buffers = header.get("buffers")
    buf = buffers[i] if isinstance(buffers, list) and 0 <= i < len(buffers) else None
    if not isinstance(buf, dict):
        return None
    uri = buf.get("uri")
    if isinstance(uri, str) and uri.startswith(DATA_URI) and "base64," in uri:
        try:
            return base64.b64decode(uri.split("base64,", 1)[1], validate=False)
        except ValueError:
            return None
    if uri is None and fmt == "glb" and i == 0:
        return bin_chunk(data)
    return None


def bin_chunk(data: bytes) -> bytes | None:
    """The BIN chunk of a complete GLB (the chunk after the JSON one); None when absent."""
    (json_len,) = struct.unpack_from("<I", data, HEADER_BYTES)
    start = HEADER_BYTES + CHUNK_HEADER_BYTES + json_len
    if start + CHUNK_HEADER_BYTES > len(data):
        return None
    length, kind = struct.unpack_from("<II", data, start)
    if kind != CHUNK_BIN:
        return None
    body = start + CHUNK_HEADER_BYTES
    return data[body:body + length]
