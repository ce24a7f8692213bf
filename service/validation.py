"""Cheap checks of an upload before it is enqueued: file name, format, glTF header, options.

Only checks that cost a header read happen here; geometry problems (NaN vertices, no faces,
unparseable bodies) are found by the worker when it loads the mesh, and end the job
``failed`` with the typed error. Imports neither FastAPI nor Celery.
"""

from __future__ import annotations

import json
import struct
import unicodedata
from typing import Any

from pydantic import ValidationError

from autoragdoll.pipeline.errors import EmptyMesh, ExternalReference, UnreadableMesh
from autoragdoll.pipeline.mesh_io import detect_format
from autoragdoll.pipeline.options import PipelineOptions

MAX_FILENAME_CHARS = 255
GLB_MAGIC = b"glTF"
GLB_HEADER_BYTES = 12
GLB_CHUNK_HEADER_BYTES = 8
GLB_JSON_CHUNK = 0x4E4F534A
STAGE = "upload"


class InvalidUpload(ValueError):
    """A request-level defect (file name, options) with the problem code to answer with."""

    def __init__(self, code: str, detail: str, errors: list[dict[str, Any]] | None = None) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail
        self.errors = errors or []


def check_filename(filename: str | None) -> str:
    """The client's file name if it is a plain name; refuse paths and control characters.

    The name is only echoed back and used for the extension; inputs are stored as
    ``input.<format>`` whatever the client sent.
    """
    name = filename or ""
    bad = (
        not name or len(name) > MAX_FILENAME_CHARS or name in (".", "..")
        or any(c in name for c in "/\\")
        or any(unicodedata.category(c).startswith("C") for c in name)
    )
    if bad:
        raise InvalidUpload(
            "invalid-filename",
            f"file name must be a plain name without path parts or control characters, "
            f"got {name!r}",
        )
    return name


def parse_options(raw: str | None) -> PipelineOptions:
    """The ``options`` form field (a JSON object) as PipelineOptions; {} when absent."""
    if raw is None or not raw.strip():
        return PipelineOptions()
    try:
        value = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise InvalidUpload("invalid-request", f"options is not valid JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise InvalidUpload("invalid-request",
                            f"options must be a JSON object, got {type(value).__name__}")
    try:
        return PipelineOptions.model_validate(value)
    except ValidationError as exc:
        errors = [{"loc": ["options", *map(str, e["loc"])], "msg": e["msg"], "type": e["type"]}
                  for e in exc.errors()]
        raise InvalidUpload("invalid-request", f"options are invalid: {exc.error_count()} "
                            "error(s)", errors) from exc


def check_mesh_upload(data: bytes, filename: str) -> str:
    """The upload's format; raise the pipeline's typed error when it is cheaply refusable."""
    if not data:
        raise EmptyMesh("upload is empty (0 bytes)", stage=STAGE)
    fmt = detect_format(data, filename)
    if fmt in ("gltf", "glb"):
        check_gltf_header(data, fmt)
    return fmt


def check_gltf_header(data: bytes, fmt: str) -> None:
    """Refuse a GLB whose length disagrees with its header, and any buffer or image URI
    that is not a ``data:`` URI (``file:``, ``http:``, relative paths)."""
    header = _gltf_json(data, fmt)
    for kind in ("buffers", "images"):
        entries = header.get(kind, [])
        for i, entry in enumerate(entries if isinstance(entries, list) else []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if uri is not None and not (isinstance(uri, str) and uri.startswith("data:")):
                raise ExternalReference(
                    f"glTF {kind[:-1]} {i} refers to external URI {str(uri)[:200]!r}; only "
                    "self-contained files (GLB or data: URIs) are accepted", stage=STAGE,
                )


def _gltf_json(data: bytes, fmt: str) -> dict[str, Any]:
    """The JSON of a .gltf, or the JSON chunk of a complete .glb."""
    try:
        if fmt == "gltf":
            value = json.loads(data.decode("utf-8-sig"))
        else:
            value = json.loads(_glb_json_chunk(data).decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise UnreadableMesh(f"cannot read the {fmt} header: {exc}", stage=STAGE) from exc
    if not isinstance(value, dict):
        raise UnreadableMesh(f"{fmt} header is not a JSON object", stage=STAGE)
    return value


def _glb_json_chunk(data: bytes) -> bytes:
    """JSON chunk bytes of a GLB whose declared length matches the upload."""
    if len(data) < GLB_HEADER_BYTES + GLB_CHUNK_HEADER_BYTES or not data.startswith(GLB_MAGIC):
        raise ValueError(f"GLB too short for its header ({len(data)} bytes)")
    _, declared = struct.unpack_from("<II", data, 4)
    if declared != len(data):
        raise ValueError(f"GLB header declares {declared} bytes but the upload has {len(data)} "
                         "(truncated or padded)")
    length, kind = struct.unpack_from("<II", data, GLB_HEADER_BYTES)
    start = GLB_HEADER_BYTES + GLB_CHUNK_HEADER_BYTES
    if kind != GLB_JSON_CHUNK or start + length > len(data):
        raise ValueError("first GLB chunk is not a complete JSON chunk")
    return data[start:start + length]
