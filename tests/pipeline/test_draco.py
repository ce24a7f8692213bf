"""Draco-compressed glTF: decoded to the same mesh and rig as the plain file, held to the
size caps before decoding, and refused clearly when the payload is no Draco mesh."""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import DracoPy
import numpy as np
import pytest

from autoragdoll.pipeline import draco, glb, mesh_io, samples
from autoragdoll.pipeline.errors import PipelineError
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from tests.conftest import require_shared_models
from tests.pipeline.draco_files import compress
from tests.pipeline.test_gltf_export import assert_clean, validate

OPTIONS = PipelineOptions()
BITS = 14


def humanoid_glb() -> bytes:
    return bytes(samples.humanoid(segments=10).mesh.export(file_type="glb"))


def load(data: bytes, fmt: str = "glb", options: PipelineOptions = OPTIONS) -> Any:
    return mesh_io.load_mesh(data, file_type=fmt, options=options)


def as_gltf_text(data: bytes) -> bytes:
    """The GLB as a .gltf whose one buffer is a base64 data: URI."""
    doc = json.loads(glb.json_chunk(data))
    blob = glb.bin_chunk(data) or b""
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    return json.dumps(doc).encode()


def assert_same_mesh(plain: Any, decoded: Any) -> None:
    """Same vertices in the same order (within a quantization step) and the same faces."""
    size = float(np.ptp(plain.vertices, axis=0).max())
    assert plain.vertices.shape == decoded.vertices.shape
    assert np.abs(plain.vertices - decoded.vertices).max() <= 2.0 * size / (2**BITS - 1)
    assert np.array_equal(plain.faces, decoded.faces)


@pytest.mark.parametrize("level", [0, 7], ids=["sequential", "edgebreaker"])
def test_a_draco_glb_loads_as_the_plain_one(level: int) -> None:
    plain = humanoid_glb()
    assert_same_mesh(load(plain), load(compress(plain, compression_level=level,
                                                quantization_bits=BITS)))


def test_a_draco_gltf_with_a_data_uri_loads_as_the_plain_one() -> None:
    plain = humanoid_glb()
    assert_same_mesh(load(plain), load(as_gltf_text(compress(plain)), "gltf"))


def test_the_decoded_file_is_valid_gltf_without_the_extension(tmp_path: Path) -> None:
    packed = compress(humanoid_glb())
    data, header, quantum = draco.decompress(packed, "glb", glb.read_json(packed),
                                             max_elements=10**6)
    assert "KHR_draco_mesh_compression" not in json.dumps(header)
    assert 0.0 < quantum <= 1.5 / (2**BITS - 1)
    assert_clean(validate(data, tmp_path))


def test_a_plain_file_passes_through_untouched() -> None:
    plain = humanoid_glb()
    header = glb.read_json(plain)
    assert draco.decompress(plain, "glb", header, max_elements=10**6) == (plain, header, 0.0)


@pytest.mark.parametrize("name", ["cesiumman", "robot_expressive"])
def test_a_draco_skinned_character_gets_the_same_rig(name: str) -> None:
    """Skin, bind pose and parts survive: a few primitives each quantized on its own grid
    rig as the plain file does (their seams welded again)."""
    plain = (require_shared_models() / f"{name}.glb").read_bytes()
    a = run_pipeline(MeshSource(plain, "glb"))
    b = run_pipeline(MeshSource(compress(plain), "glb"))
    assert np.array_equal(a.mesh.rig_mask, b.mesh.rig_mask)
    assert a.skeleton.names == b.skeleton.names
    height = float(np.ptp(a.mesh.vertices, axis=0).max())
    assert np.abs(a.skeleton.positions - b.skeleton.positions).max() < 1e-3 * height


@pytest.mark.parametrize("level", [0, 1, 7])
def test_the_header_counts_are_what_decoding_gives(level: int) -> None:
    rng = np.random.default_rng(level)
    points = rng.random((300, 3)).astype(np.float32)
    faces = rng.integers(0, 300, (500, 3)).astype(np.uint32)
    payload = DracoPy.encode(points, faces, compression_level=level, preserve_order=level == 0)
    decoded = DracoPy.decode(payload)
    assert draco.declared_counts(payload) == (len(decoded.points), len(decoded.faces))


def test_too_many_faces_are_refused_before_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    packed = compress(humanoid_glb())
    declared = json.loads(glb.json_chunk(packed))["accessors"]
    faces = max(a["count"] for a in declared if a["type"] == "SCALAR") // 3

    def never(_: bytes) -> None:
        raise AssertionError("decoded a payload over the limit")

    monkeypatch.setattr(DracoPy, "decode", never)
    header = glb.read_json(packed)
    with pytest.raises(PipelineError, match="declares") as info:
        draco.check_payloads(header, packed, "glb", max_vertices=10**6, max_faces=faces - 1)
    assert info.value.code == "mesh-too-large"


def test_a_payload_lying_about_its_size_is_refused_at_load() -> None:
    """The JSON may claim a few faces; the payload's own header is what counts."""
    packed = compress(humanoid_glb())
    small = PipelineOptions(max_faces=100, max_vertices=300)
    doc = json.loads(glb.json_chunk(packed))
    for acc in doc["accessors"]:
        acc["count"] = min(acc["count"], 3)
    lying = glb.pack(json.dumps(doc).encode(), glb.bin_chunk(packed) or b"")
    with pytest.raises(PipelineError) as info:
        load(lying, options=small)
    assert info.value.code == "mesh-too-large"


def test_a_point_cloud_or_a_cut_payload_is_unreadable() -> None:
    points = np.random.default_rng(1).random((50, 3)).astype(np.float32)
    with pytest.raises(PipelineError, match="point cloud") as info:
        draco.declared_counts(DracoPy.encode(points))
    assert info.value.code == "unreadable-mesh"
    packed = compress(humanoid_glb())
    doc = json.loads(glb.json_chunk(packed))
    view = doc["bufferViews"][-1]
    view["byteLength"] //= 2  # the header survives, the rest is cut
    cut = glb.pack(json.dumps(doc).encode(), glb.bin_chunk(packed) or b"")
    with pytest.raises(PipelineError) as info:
        load(cut)
    assert info.value.code == "unreadable-mesh"
