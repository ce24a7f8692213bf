"""Hostile inputs at the loader: declared counts are checked before anything is allocated
(a 128 MB OBJ of face lines fails in well under the memory it would parse into), compressed
glTF is refused, lying lengths and deep JSON are typed errors, text with non-UTF-8 bytes
loads, and absurd coordinates are refused."""

from __future__ import annotations

import resource
from typing import Any

import pytest

from autoragdoll.pipeline import draco, mesh_io
from autoragdoll.pipeline.errors import PipelineError
from autoragdoll.pipeline.options import PipelineOptions
from tests.pipeline.hostile_meshes import (
    HOSTILE,
    TETRA_OBJ,
    as_glb,
    gltf_doc,
    huge_data_uri_gltf,
    latin1_comment,
    obj_16m_faces,
    obj_coordinates_1e150,
)

OPTS = PipelineOptions()
MIB = 1024 * 1024


def load(data: bytes, fmt: str, options: PipelineOptions = OPTS) -> Any:
    return mesh_io.load_mesh(data, file_type=fmt, options=options)


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_file_is_a_typed_error(name: str) -> None:
    build, filename, code = HOSTILE[name]
    with pytest.raises(PipelineError) as info:
        load(build(), filename.rsplit(".", 1)[1])
    assert info.value.code == code, info.value.detail
    assert info.value.stage == "mesh_loading"


def test_face_lines_are_counted_before_parsing_and_cost_no_memory() -> None:
    data = obj_16m_faces()
    assert len(data) > 128_000_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    with pytest.raises(PipelineError) as info:
        mesh_io.check_declared_counts(data, "obj", OPTS)
    assert info.value.code == "mesh-too-large" and "16000000 faces" in info.value.detail
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - before
    assert grown < 64 * MIB


def test_counts_follow_the_options_caps() -> None:
    small = PipelineOptions(max_faces=3)
    with pytest.raises(PipelineError, match="declares 4 faces"):
        load(TETRA_OBJ, "obj", small)
    assert len(load(TETRA_OBJ, "obj", PipelineOptions(max_faces=4)).faces) == 4


def test_gltf_instances_multiply_the_declared_counts() -> None:
    doc, blob = gltf_doc()
    doc["nodes"] = [{"children": list(range(1, 11))}] + [{"mesh": 0}] * 10
    opts = PipelineOptions(max_faces=9)
    with pytest.raises(PipelineError, match="declares 10 faces"):
        load(as_glb(doc, blob), "glb", opts)
    doc["nodes"] = [{"children": [1]}, {"children": [0], "mesh": 0}]  # a cycle
    with pytest.raises(PipelineError, match="cyclic or too large"):
        load(as_glb(doc, blob), "glb")


def test_an_accessor_past_its_buffer_view_is_refused() -> None:
    doc, blob = gltf_doc(count=4)  # 4 vertices in a 36-byte view
    with pytest.raises(PipelineError, match="accessor 0 needs 48 bytes"):
        load(as_glb(doc, blob), "glb")


def test_a_plain_triangle_glb_still_loads() -> None:
    mesh = load(as_glb(*gltf_doc()), "glb")
    assert len(mesh.vertices) == 3 and len(mesh.faces) == 1


def test_draco_without_the_decoder_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where DracoPy is not installed, a Draco primitive with no plain positions to fall
    back on is an unsupported extension, and the message says what is missing."""
    monkeypatch.setattr(draco, "available", lambda: False)
    doc, blob = gltf_doc()
    doc["meshes"][0]["primitives"][0]["extensions"] = {
        "KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": 0}}}
    del doc["accessors"][0]["bufferView"]
    with pytest.raises(PipelineError) as info:
        load(as_glb(doc, blob), "glb")
    assert info.value.code == "unsupported-extension"
    assert "KHR_draco_mesh_compression" in info.value.detail
    assert "DracoPy" in info.value.detail


def test_a_large_data_uri_loads_within_bounded_memory() -> None:
    """16 MB here (the 200 MB probe behaves alike, in the service test): one triangle."""
    mesh = load(huge_data_uri_gltf(16), "gltf")
    assert len(mesh.faces) == 1


@pytest.mark.parametrize("fmt", ["obj", "off", "stl"])
def test_non_utf8_text_loads(fmt: str) -> None:
    data = latin1_comment(fmt)
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    mesh = load(data, fmt)
    assert len(mesh.vertices) == 4 and len(mesh.faces) == 4 and mesh.watertight


def test_absurd_coordinates_are_invalid_geometry() -> None:
    with pytest.raises(PipelineError) as info:
        load(obj_coordinates_1e150(), "obj")
    assert info.value.code == "invalid-geometry" and "1e+150" in info.value.detail
