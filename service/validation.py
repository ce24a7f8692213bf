"""Cheap checks of an upload before it is enqueued: file name, format, glTF header, options.

Only checks that cost a header read happen here; geometry problems (NaN vertices, no faces,
unparseable bodies) are found by the worker when it loads the mesh, and end the job
``failed`` with the typed error. Imports neither FastAPI nor Celery.
"""

from __future__ import annotations

import json
import unicodedata
from typing import Any

from pydantic import ValidationError

from autoragdoll.pipeline import draco, glb
from autoragdoll.pipeline.errors import EmptyMesh
from autoragdoll.pipeline.mesh_io import (
    check_declared_counts,
    check_gltf_extensions,
    detect_format,
    vertex_cap,
)
from autoragdoll.pipeline.options import PipelineOptions

MAX_FILENAME_CHARS = 255
STAGE = "upload"
MAX_DETAIL_CHARS = 200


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
    except RecursionError as exc:
        raise InvalidUpload("invalid-request", "options is nested too deeply") from exc
    except ValueError as exc:  # JSONDecodeError, and integers past Python's digit limit
        raise InvalidUpload("invalid-request",
                            f"options is not valid JSON: {str(exc)[:MAX_DETAIL_CHARS]}") from exc
    if value is None:  # "null": the defaults, as when the field is omitted
        return PipelineOptions()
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


def apply_ceilings(options: PipelineOptions, *, max_vertices: int, max_faces: int
                   ) -> PipelineOptions:
    """The options under the server's mesh-size ceilings: a value the client set may only
    lower a ceiling (422 above it); an unset one becomes the ceiling."""
    ceilings = {"max_vertices": max_vertices, "max_faces": max_faces}
    errors = [{"loc": ["options", name], "type": "less_than_equal",
               "msg": f"the server allows at most {limit}; options may only lower it"}
              for name, limit in ceilings.items()
              if name in options.model_fields_set and getattr(options, name) > limit]
    if errors:
        raise InvalidUpload("invalid-request", "options exceed the server's limits", errors)
    return options.model_copy(update={
        name: min(getattr(options, name), limit) if name in options.model_fields_set else limit
        for name, limit in ceilings.items()})


def check_mesh_upload(data: bytes, filename: str, options: PipelineOptions | None = None) -> str:
    """The upload's format; raise the pipeline's typed error when it is cheaply refusable
    (a bad glTF header, or declared element counts over the options' caps)."""
    if not data:
        raise EmptyMesh("upload is empty (0 bytes)", stage=STAGE)
    fmt = detect_format(data, filename)
    opts = options or PipelineOptions()
    if fmt in ("gltf", "glb"):
        check_gltf_header(data, fmt)
    check_declared_counts(data, fmt, opts, stage=STAGE)
    if fmt in ("gltf", "glb"):
        draco.check_payloads(glb.read_json(data, fmt, stage=STAGE), data, fmt,
                             max_vertices=vertex_cap(opts), max_faces=opts.max_faces, stage=STAGE)
    return fmt


def check_gltf_header(data: bytes, fmt: str) -> None:
    """Refuse an incomplete GLB, any buffer or image URI that is not a base64 ``data:``
    URI (the pipeline's own check, see :func:`autoragdoll.pipeline.glb.check_self_contained`),
    and compressed geometry (Draco, meshopt)."""
    glb.check_self_contained(data, fmt, stage=STAGE)
    check_gltf_extensions(glb.read_json(data, fmt, stage=STAGE), stage=STAGE)
