"""Mesh loading stage: formats, safety against external references, cleaning, bodies."""

from __future__ import annotations

import base64
import builtins
import io
import json
import os
import socket
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from autoragdoll.pipeline import errors, mesh_io
from autoragdoll.pipeline.options import SUPPORTED_FORMATS, PipelineOptions
from autoragdoll.pipeline.results import Mesh

SHARED_MODELS = Path(__file__).resolve().parents[2].parent / "shared" / "models"
SHARED_SKIP = "../shared/models not present (fresh clone)"
SIDECARS = (".tgf", "_rig.txt", ".md")
MODEL_FILES = (
    sorted(p.name for p in SHARED_MODELS.iterdir() if not p.name.endswith(SIDECARS))
    if SHARED_MODELS.is_dir() else []
)
SKINNED = ("cesiumman.glb", "fox.glb", "sinbad.glb", "robot_expressive.glb", "riggedsimple.glb")
FORBIDDEN = ("/etc/passwd", "x.bin", "../../x", "x.mtl", "tex.png")
FLOAT32_TOL = 1e-5

OPTS = PipelineOptions()


def _bytes(exported: Any) -> bytes:
    """trimesh export output (str, bytes or a one-file dict) as bytes."""
    if isinstance(exported, dict):
        (exported,) = exported.values()
    return exported.encode() if isinstance(exported, str) else bytes(exported)


def _obj(vertices: list[tuple[float, float, float]], faces: list[tuple[int, int, int]],
         header: str = "") -> bytes:
    lines = [header] + [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode()


def _gltf(nodes: list[dict[str, Any]], mesh: trimesh.Trimesh, *, buffer_uri: str | None = None,
          extra: dict[str, Any] | None = None) -> bytes:
    """A hand-written .gltf holding ``mesh`` as mesh 0, buffer as a data: URI by default."""
    pos = np.asarray(mesh.vertices, np.float32)
    idx = np.asarray(mesh.faces, np.uint32).reshape(-1)
    blob = idx.tobytes() + pos.tobytes()
    uri = buffer_uri or "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    doc: dict[str, Any] = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [i for i, n in enumerate(nodes) if n.pop("root", False)]}],
        "nodes": nodes,
        "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [0.2, 0.4, 0.6, 1.0]}}],
        "buffers": [{"byteLength": len(blob), "uri": uri}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": idx.nbytes, "target": 34963},
            {"buffer": 0, "byteOffset": idx.nbytes, "byteLength": pos.nbytes, "target": 34962},
        ],
        "accessors": [
            {"bufferView": 0, "componentType": 5125, "count": len(idx), "type": "SCALAR"},
            {"bufferView": 1, "componentType": 5126, "count": len(pos), "type": "VEC3",
             "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
        ],
    }
    doc.update(extra or {})
    return json.dumps(doc).encode()


def _box_gltf(buffer_uri: str | None = None, extra: dict[str, Any] | None = None) -> bytes:
    return _gltf([{"mesh": 0, "root": True}], trimesh.creation.box(), buffer_uri=buffer_uri,
                 extra=extra)


def _assert_valid(mesh: Mesh) -> None:
    """Invariants every loaded Mesh satisfies."""
    n = len(mesh.vertices)
    assert mesh.vertices.shape == (n, 3) and np.isfinite(mesh.vertices).all()
    assert mesh.faces.min() >= 0 and mesh.faces.max() < n
    assert np.bincount(mesh.faces.reshape(-1), minlength=n).min() > 0  # no unreferenced
    assert mesh.normals.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-9)
    labels = np.unique(mesh.component)
    np.testing.assert_array_equal(labels, np.arange(len(labels)))
    assert mesh.rig_mask[mesh.component == 0].all()
    assert np.isclose(np.linalg.norm(mesh.up), 1.0)
    for arr in (mesh.vertices, mesh.faces, mesh.normals, mesh.component, mesh.rig_mask, mesh.up):
        assert not arr.flags.writeable


# ---------------------------------------------------------------------------- formats


@pytest.mark.parametrize("fmt", SUPPORTED_FORMATS)
def test_round_trip_every_format(humanoid_sample: Any, fmt: str) -> None:
    tm = humanoid_sample.mesh
    kwargs = {"embed_buffers": True} if fmt == "gltf" else {}
    data = _bytes(tm.export(file_type=fmt, **kwargs))
    mesh = mesh_io.load_mesh(data, file_type=fmt, options=OPTS)
    _assert_valid(mesh)
    assert len(mesh.vertices) == len(tm.vertices)
    assert len(mesh.faces) == len(tm.faces)
    np.testing.assert_allclose(mesh.vertices.min(0), tm.bounds[0], atol=FLOAT32_TOL)
    np.testing.assert_allclose(mesh.vertices.max(0), tm.bounds[1], atol=FLOAT32_TOL)
    assert mesh.watertight and mesh.source_format == fmt
    assert mesh_io.detect_format(data, f"upload.{fmt}") == fmt
    assert mesh_io.detect_format(data, "upload") == fmt


def test_file_type_case_and_dot_and_unsupported() -> None:
    data = _bytes(trimesh.creation.box().export(file_type="stl"))
    assert len(mesh_io.load_mesh(data, file_type=".STL", options=OPTS).faces) == 12
    with pytest.raises(errors.UnsupportedFormat) as info:
        mesh_io.load_mesh(data, file_type="3ds", options=OPTS)
    assert info.value.stage == "mesh_loading" and "3ds" in info.value.detail


def test_load_path_uses_extension(tmp_path: Path) -> None:
    path = tmp_path / "box.PLY"
    path.write_bytes(_bytes(trimesh.creation.box(extents=(1, 2, 3)).export(file_type="ply")))
    mesh = mesh_io.load_path(path)
    np.testing.assert_allclose(np.ptp(mesh.vertices, axis=0), (1, 2, 3))
    assert mesh.source_format == "ply"


# ---------------------------------------------------------------------------- detect_format


def test_detect_format_disagreement_and_unknown() -> None:
    ply = _bytes(trimesh.creation.box().export(file_type="ply"))
    with pytest.raises(errors.UnsupportedFormat, match="looks like ply"):
        mesh_io.detect_format(ply, "upload.stl")
    with pytest.raises(errors.UnsupportedFormat, match="cannot tell"):
        mesh_io.detect_format(b"\x00\x01garbage" * 10, "upload.bin")
    # content not recognised but the extension is: the load will judge the bytes
    assert mesh_io.detect_format(b"\x00\x01garbage" * 10, "upload.obj") == "obj"
    # content recognised, extension unknown
    assert mesh_io.detect_format(ply, "upload.dat") == "ply"


def test_detect_format_headers() -> None:
    assert mesh_io.detect_format(b"# comment\nOFF\n3 1 0\n", "a") == "off"
    assert mesh_io.detect_format(b"solid x\nendsolid x\n", "a") == "stl"
    assert mesh_io.detect_format(b"mtllib a.mtl\nv 0 0 0\n", "a") == "obj"
    assert mesh_io.detect_format(b'  {"asset": {}}', "a") == "gltf"
    assert mesh_io.detect_format(b"glTF" + bytes(16), "a") == "glb"
    binary_stl = bytes(80) + struct.pack("<I", 2) + bytes(100)
    assert mesh_io.detect_format(binary_stl, "a") == "stl"
    assert mesh_io.detect_format(binary_stl[:-1], "a.stl") == "stl"  # by extension only


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("fmt", SUPPORTED_FORMATS)
def test_garbage_is_unreadable(fmt: str) -> None:
    garbage = np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    with pytest.raises(errors.UnreadableMesh) as info:
        mesh_io.load_mesh(garbage, file_type=fmt, options=OPTS)
    assert info.value.stage == "mesh_loading"
    assert "\n" not in info.value.detail and info.value.detail


@pytest.mark.parametrize("fmt", ["stl", "ply", "glb", "off"])
@pytest.mark.parametrize("keep", [0.5, 0.9])
def test_truncated_is_unreadable(fmt: str, keep: float) -> None:
    data = _bytes(trimesh.creation.box().export(file_type=fmt))
    with pytest.raises(errors.UnreadableMesh) as info:
        mesh_io.load_mesh(data[: int(len(data) * keep)], file_type=fmt, options=OPTS)
    assert info.value.stage == "mesh_loading"


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_coordinates(bad: str) -> None:
    data = f"v 0 0 0\nv 1 0 0\nv {bad} 1 0\nf 1 2 3\n".encode()
    with pytest.raises(errors.InvalidGeometry) as info:
        mesh_io.load_mesh(data, file_type="obj", options=OPTS)
    assert info.value.stage == "mesh_loading" and "index 2" in info.value.detail


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\n",  # points only
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\nl 2 3\n",  # lines only
        b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",  # one zero-area face
        b"# nothing here\nv 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n",
    ],
)
def test_empty_meshes(data: bytes) -> None:
    with pytest.raises(errors.EmptyMesh) as info:
        mesh_io.load_mesh(data, file_type="obj", options=OPTS)
    assert info.value.stage == "mesh_loading"


def test_size_limits(humanoid_sample: Any) -> None:
    tm = humanoid_sample.mesh
    data = _bytes(tm.export(file_type="ply"))
    nv, nf = len(tm.vertices), len(tm.faces)
    exact = PipelineOptions(max_vertices=nv, max_faces=nf)
    assert len(mesh_io.load_mesh(data, file_type="ply", options=exact).vertices) == nv
    for opts, word in ((PipelineOptions(max_vertices=nv - 1), "vertices"),
                       (PipelineOptions(max_faces=nf - 1), "faces")):
        with pytest.raises(errors.MeshTooLarge) as info:
            mesh_io.load_mesh(data, file_type="ply", options=opts)
        assert info.value.stage == "mesh_loading" and word in info.value.detail


def test_degenerate_faces_and_unreferenced_vertices_removed() -> None:
    box = trimesh.creation.box()
    verts = [tuple(v) for v in box.vertices] + [(9.0, 9.0, 9.0), (0.5, 0.5, 0.5)]
    faces = [tuple(f) for f in box.faces] + [(0, 0, 1), (0, 1, 1)]
    mesh = mesh_io.load_mesh(_obj(verts, faces), file_type="obj", options=OPTS)
    assert len(mesh.vertices) == 8 and len(mesh.faces) == 12
    assert np.abs(mesh.vertices).max() == pytest.approx(0.5)


def test_seams_are_merged_into_one_body() -> None:
    box = trimesh.creation.box()
    box.unmerge_vertices()
    verts = [tuple(v) for v in box.vertices]
    faces = [tuple(f) for f in box.faces]
    mesh = mesh_io.load_mesh(_obj(verts, faces), file_type="obj", options=OPTS)
    assert len(mesh.vertices) == 8 and mesh.component.max() == 0 and mesh.watertight


# ---------------------------------------------------------------------------- references


class _AccessSpy:
    """Records every path opened and refuses every socket connection."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.paths: list[str] = []
        self.connects: list[Any] = []
        real_open, real_os_open = builtins.open, os.open

        def spy_open(file: Any, *args: Any, **kwargs: Any) -> Any:
            self.paths.append(str(file))
            return real_open(file, *args, **kwargs)

        def spy_os_open(path: Any, *args: Any, **kwargs: Any) -> Any:
            self.paths.append(str(path))
            return real_os_open(path, *args, **kwargs)

        def refuse(sock: Any, address: Any) -> None:
            self.connects.append(address)
            raise OSError("network access during a mesh load")

        monkeypatch.setattr(builtins, "open", spy_open)
        monkeypatch.setattr(io, "open", spy_open)
        monkeypatch.setattr(os, "open", spy_os_open)
        monkeypatch.setattr(socket.socket, "connect", refuse)

    def assert_untouched(self) -> None:
        touched = [p for p in self.paths if any(f in p for f in FORBIDDEN)]
        assert touched == [] and self.connects == []


@pytest.fixture()
def refused(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Names the loader's resolver was asked for (and refused)."""
    asked: list[str] = []

    class Spy(mesh_io.RefusingResolver):
        def get(self, key: str) -> bytes:
            asked.append(key)
            return super().get(key)

    monkeypatch.setattr(mesh_io, "RefusingResolver", Spy)
    return asked


@pytest.mark.parametrize("mtllib", ["/etc/passwd", "../../x", "x.mtl"])
def test_obj_mtllib_refused_but_geometry_loads(
    monkeypatch: pytest.MonkeyPatch, refused: list[str], mtllib: str
) -> None:
    box = trimesh.creation.box()
    header = f"mtllib {mtllib}\nusemtl skin\n"
    data = _obj([tuple(v) for v in box.vertices], [tuple(f) for f in box.faces], header)
    data = data.replace(b"usemtl skin\n", b"usemtl skin\nvt 0 0\nvt 1 0\nvt 0 1\n")
    spy = _AccessSpy(monkeypatch)
    mesh = mesh_io.load_mesh(data, file_type="obj", options=OPTS)
    spy.assert_untouched()
    assert refused == [mtllib]
    assert len(mesh.faces) == 12 and mesh.color is None


def test_ply_texture_file_refused(monkeypatch: pytest.MonkeyPatch, refused: list[str]) -> None:
    data = (
        b"ply\nformat ascii 1.0\ncomment TextureFile /etc/passwd\nelement vertex 3\n"
        b"property float x\nproperty float y\nproperty float z\nproperty float s\n"
        b"property float t\nelement face 1\nproperty list uchar int vertex_indices\n"
        b"end_header\n0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n"
    )
    spy = _AccessSpy(monkeypatch)
    mesh = mesh_io.load_mesh(data, file_type="ply", options=OPTS)
    spy.assert_untouched()
    assert refused == ["/etc/passwd"] and len(mesh.faces) == 1


@pytest.mark.parametrize(
    "uri", ["file:///etc/passwd", "http://127.0.0.1:9/x.bin", "x.bin", "../../x", "/etc/passwd"]
)
def test_gltf_external_buffer_rejected(monkeypatch: pytest.MonkeyPatch, refused: list[str],
                                       uri: str) -> None:
    data = _box_gltf(buffer_uri=uri)
    spy = _AccessSpy(monkeypatch)
    with pytest.raises(errors.ExternalReference) as info:
        mesh_io.load_mesh(data, file_type="gltf", options=OPTS)
    spy.assert_untouched()
    assert uri in info.value.detail and info.value.stage == "mesh_loading"


def _glb_with_extra_buffer(uri: str) -> bytes:
    """A box GLB whose JSON chunk gains a second buffer pointing at ``uri``."""
    data = _bytes(trimesh.creation.box().export(file_type="glb"))
    length = struct.unpack_from("<I", data, 12)[0]
    header = json.loads(data[20:20 + length])
    header["buffers"].append({"byteLength": 4, "uri": uri})
    chunk = json.dumps(header).encode()
    chunk += b" " * (-len(chunk) % 4)
    rest = data[20 + length:]
    body = struct.pack("<II", len(chunk), 0x4E4F534A) + chunk + rest
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


def test_glb_external_second_buffer_rejected(monkeypatch: pytest.MonkeyPatch) -> None:
    data = _glb_with_extra_buffer("file:///etc/passwd")
    inline = _glb_with_extra_buffer("data:application/octet-stream;base64,AAAAAA==")
    assert len(mesh_io.load_mesh(inline, file_type="glb", options=OPTS).faces) == 12
    spy = _AccessSpy(monkeypatch)
    with pytest.raises(errors.ExternalReference, match="/etc/passwd"):
        mesh_io.load_mesh(data, file_type="glb", options=OPTS)
    spy.assert_untouched()
    with pytest.raises(errors.UnreadableMesh, match="base64"):
        mesh_io.load_mesh(_glb_with_extra_buffer("data:,abcd"), file_type="glb", options=OPTS)


@pytest.mark.parametrize("uri", ["file:///etc/passwd", "tex.png"])
def test_gltf_external_image_rejected(monkeypatch: pytest.MonkeyPatch, refused: list[str],
                                      uri: str) -> None:
    """The same answer as the service's upload check: an image outside the file is refused."""
    images = {"images": [{"uri": uri}], "textures": [{"source": 0}]}
    data = _box_gltf(extra=images)
    spy = _AccessSpy(monkeypatch)
    with pytest.raises(errors.ExternalReference, match="image 0"):
        mesh_io.load_mesh(data, file_type="gltf", options=OPTS)
    spy.assert_untouched()
    assert refused == []


def test_gltf_inline_image_is_kept() -> None:
    png = "data:image/png;base64," + base64.b64encode(b"\x89PNG\r\n\x1a\n").decode()
    data = _box_gltf(extra={"images": [{"uri": png}], "textures": [{"source": 0}]})
    assert len(mesh_io.load_mesh(data, file_type="gltf", options=OPTS).faces) == 12


def test_service_and_pipeline_give_the_same_answer() -> None:
    """One check: the upload validation and the loader refuse the same glTF the same way."""
    from autoragdoll.service.validation import check_gltf_header

    for data, fmt, error in (
        (_box_gltf(buffer_uri="x.bin"), "gltf", errors.ExternalReference),
        (_glb_with_extra_buffer("data:,abcd"), "glb", errors.UnreadableMesh),
        (_bytes(trimesh.creation.box().export(file_type="glb")) + b"\0" * 4, "glb",
         errors.UnreadableMesh),
    ):
        with pytest.raises(error) as upload:
            check_gltf_header(data, fmt)
        with pytest.raises(error) as loading:
            mesh_io.load_mesh(data, file_type=fmt, options=OPTS)
        assert upload.value.detail == loading.value.detail


def test_resolver_refuses_everything() -> None:
    resolver = mesh_io.RefusingResolver()
    with pytest.raises(errors.ExternalReference):
        resolver.get("/etc/passwd")
    with pytest.raises(errors.ExternalReference):
        resolver["x.mtl"]
    assert "x.mtl" not in resolver and resolver.refused == ["/etc/passwd", "x.mtl"]


# ---------------------------------------------------------------------------- scenes


def test_scene_node_transforms_applied() -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    quarter_turn_z = [0.0, 0.0, float(np.sin(np.pi / 4)), float(np.cos(np.pi / 4))]
    nodes = [
        {"translation": [10.0, 0.0, 0.0], "children": [1], "root": True},
        {"rotation": quarter_turn_z, "mesh": 0},
        {"translation": [0.0, -5.0, 0.0], "scale": [2.0, 2.0, 2.0], "mesh": 0, "root": True},
    ]
    data = _gltf(nodes, box)
    mesh = mesh_io.load_mesh(data, file_type="gltf", options=OPTS)
    assert mesh.component.max() == 1 and len(mesh.faces) == 24
    centres = {}
    for k in (0, 1):
        v = mesh.vertices[mesh.component == k]
        centres[k] = (v.mean(0), np.ptp(v, axis=0))
    placed = sorted(centres.values(), key=lambda c: c[0][0])
    (scaled_c, scaled_ext), (rotated_c, rotated_ext) = placed
    np.testing.assert_allclose(rotated_c, (10.0, 0.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(rotated_ext, (2.0, 1.0, 3.0), atol=1e-6)  # x and y swapped
    np.testing.assert_allclose(scaled_c, (0.0, -5.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(scaled_ext, (2.0, 4.0, 6.0), atol=1e-6)
    np.testing.assert_allclose(mesh.color, (0.2, 0.4, 0.6, 1.0), atol=1 / 255)


def test_mirroring_node_keeps_normals_outward() -> None:
    box = trimesh.creation.box()
    data = _gltf([{"scale": [-1.0, 1.0, 1.0], "mesh": 0, "root": True}], box)
    mesh = mesh_io.load_mesh(data, file_type="gltf", options=OPTS)
    outward = np.einsum("ij,ij->i", mesh.normals, mesh.vertices - mesh.vertices.mean(0))
    assert (outward > 0).all()


# ---------------------------------------------------------------------------- bodies


def _with_parts(base: trimesh.Trimesh, *parts: trimesh.Trimesh) -> bytes:
    return _bytes(trimesh.util.concatenate([base, *parts]).export(file_type="ply"))


def test_components_and_rig_mask(humanoid_sample: Any) -> None:
    body = humanoid_sample.mesh
    eye = trimesh.creation.icosphere(subdivisions=2, radius=0.02).apply_translation((0.04, 1.66, 0.1))
    far_prop = trimesh.creation.icosphere(subdivisions=2, radius=0.2).apply_translation((3, 0.2, 0))
    touching = trimesh.creation.icosphere(subdivisions=2, radius=0.12).apply_translation((0, 0.9, 0.2))
    data = _with_parts(body, eye, far_prop, touching)
    mesh = mesh_io.load_mesh(data, file_type="ply", options=OPTS)
    _assert_valid(mesh)
    assert mesh.component.max() == 3
    body_rows = np.arange(len(body.vertices))
    assert (mesh.component[body_rows] == 0).all() and mesh.rig_mask[body_rows].all()

    def rigged_near(point: tuple[float, float, float]) -> bool:
        nearest = np.argmin(np.linalg.norm(mesh.vertices - point, axis=1))
        return bool(mesh.rig_mask[nearest])

    assert not rigged_near((0.04, 1.66, 0.1 + 0.02))  # eye: small and inside the body's box
    assert not rigged_near((3.0, 0.2, 0.2))  # big prop away from the body
    assert rigged_near((0.0, 0.9, 0.32))  # big sphere touching the body
    everything = PipelineOptions(min_component_share=0.0)
    all_near = mesh_io.load_mesh(data, file_type="ply", options=everything)
    assert not all_near.rig_mask.all()  # the far prop still does not touch


def test_limb_assembled_from_small_parts_is_rigged() -> None:
    torso = trimesh.creation.box(extents=(1.0, 2.0, 1.0))
    thigh = trimesh.creation.box(extents=(0.1, 0.6, 0.1)).apply_translation((0.3, -1.25, 0))
    shin = trimesh.creation.box(extents=(0.1, 0.6, 0.1)).apply_translation((0.3, -1.9, 0))
    data = _with_parts(torso, thigh, shin)
    share = PipelineOptions(min_component_share=0.5)  # both leg parts are far below it
    mesh = mesh_io.load_mesh(data, file_type="ply", options=share)
    assert mesh.component.max() == 2 and mesh.rig_mask.all()


# ---------------------------------------------------------------------------- attributes


def test_up_axis_option_and_auto() -> None:
    tall_z = _bytes(trimesh.creation.box(extents=(1, 1, 3)).export(file_type="obj"))
    tall_y = _bytes(trimesh.creation.box(extents=(1, 3, 1)).export(file_type="obj"))
    auto = PipelineOptions(up_axis="auto")

    def up(data: bytes, fmt: str, opts: PipelineOptions) -> tuple[float, ...]:
        return tuple(mesh_io.load_mesh(data, file_type=fmt, options=opts).up)

    assert up(tall_z, "obj", OPTS) == (0.0, 1.0, 0.0)
    assert up(tall_z, "obj", auto) == (0.0, 0.0, 1.0)
    assert up(tall_y, "obj", auto) == (0.0, 1.0, 0.0)
    assert up(tall_z, "obj", PipelineOptions(up_axis="-x")) == (-1.0, 0.0, 0.0)
    glb = _bytes(trimesh.creation.box(extents=(1, 1, 3)).export(file_type="glb"))
    assert up(glb, "glb", auto) == (0.0, 1.0, 0.0)
    mesh = mesh_io.load_mesh(tall_z, file_type="obj", options=auto)
    assert np.ptp(mesh.vertices, axis=0)[2] == pytest.approx(3.0)  # vertices not rotated


def test_uv_and_color() -> None:
    plain = mesh_io.load_mesh(_bytes(trimesh.creation.box().export(file_type="obj")),
                              file_type="obj", options=OPTS)
    assert plain.uv is None and plain.color is None
    data = (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.25 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    textured = mesh_io.load_mesh(data, file_type="obj", options=OPTS)
    assert textured.uv is not None and textured.uv.shape == (3, 2)
    assert not textured.uv.flags.writeable
    assert sorted(textured.uv[:, 0]) == pytest.approx([0.0, 0.25, 1.0])


def test_normals_point_outward(octopus_sample: Any) -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    mesh = mesh_io.load_mesh(_bytes(sphere.export(file_type="stl")), file_type="stl", options=OPTS)
    radial = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", mesh.normals, radial).min() > 0.99
    octopus = mesh_io.load_mesh(_bytes(octopus_sample.mesh.export(file_type="glb")),
                                file_type="glb", options=OPTS)
    _assert_valid(octopus)
    agree = np.einsum("ij,ij->i", octopus.normals, octopus_sample.mesh.vertex_normals)
    assert np.median(agree) > 0.99 and agree.min() > 0.0  # none flipped


def test_large_mesh_loads_whole() -> None:
    """A 163,842-vertex sphere loads with every vertex and stays watertight (its load time
    is measured in bench/bench_pipeline.py, not asserted here)."""
    sphere = trimesh.creation.icosphere(subdivisions=7)
    data = _bytes(sphere.export(file_type="ply"))
    mesh = mesh_io.load_mesh(data, file_type="ply", options=OPTS)
    assert len(mesh.vertices) == len(sphere.vertices) and mesh.watertight
    assert np.allclose(np.sort(mesh.vertices, axis=0), np.sort(sphere.vertices, axis=0))


# ---------------------------------------------------------------------------- shared models


@pytest.mark.parametrize("name", MODEL_FILES or ["(none)"])
def test_every_shared_model_loads(name: str) -> None:
    if not SHARED_MODELS.is_dir():
        pytest.skip(SHARED_SKIP)
    path = SHARED_MODELS / name
    assert mesh_io.detect_format(path.read_bytes(), name) == path.suffix[1:]
    mesh = mesh_io.load_path(path)
    _assert_valid(mesh)
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rigged_faces = mesh.rig_mask[mesh.faces[:, 0]]
    assert area[rigged_faces].sum() >= 0.5 * area.sum()  # the main body is what gets rigged


def _glb_chunks(data: bytes) -> tuple[dict[str, Any], bytes]:
    """The JSON header and the BIN chunk of a GLB."""
    json_len = struct.unpack_from("<I", data, 12)[0]
    header = json.loads(data[20:20 + json_len])
    bin_start = 20 + json_len
    bin_len = struct.unpack_from("<I", data, bin_start)[0]
    return header, data[bin_start + 8:bin_start + 8 + bin_len]


def _world_matrices(nodes: list[dict[str, Any]]) -> list[np.ndarray]:
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}

    def local(node: dict[str, Any]) -> np.ndarray:
        if "matrix" in node:
            return np.array(node["matrix"], np.float64).reshape(4, 4).T
        x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
        m = trimesh.transformations.quaternion_matrix([w, x, y, z])
        m[:3, :3] = m[:3, :3] * np.asarray(node.get("scale", (1.0, 1.0, 1.0)))
        m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
        return m

    cache: dict[int, np.ndarray] = {}

    def world(i: int) -> np.ndarray:
        if i not in cache:
            own = local(nodes[i])
            cache[i] = world(parent[i]) @ own if i in parent else own
        return cache[i]

    return [world(i) for i in range(len(nodes))]


@pytest.mark.parametrize("name", SKINNED)
def test_skinned_bind_pose_matches_joints(name: str) -> None:
    """The mesh and the skin's bind-pose joints (mesh node world @ inverse bind) share a frame."""
    if not SHARED_MODELS.is_dir():
        pytest.skip(SHARED_SKIP)
    data = (SHARED_MODELS / name).read_bytes()
    mesh = mesh_io.load_mesh(data, file_type="glb", options=OPTS)
    header, blob = _glb_chunks(data)
    world = _world_matrices(header["nodes"])
    diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    tree = cKDTree(mesh.vertices)
    for index, skin in enumerate(header["skins"]):
        acc = header["accessors"][skin["inverseBindMatrices"]]
        view = header["bufferViews"][acc["bufferView"]]
        offset = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        ibm = np.frombuffer(blob, np.float32, acc["count"] * 16, offset).reshape(-1, 4, 4)
        node = next(i for i, n in enumerate(header["nodes"]) if n.get("skin") == index)
        joints = (world[node] @ np.linalg.inv(ibm.transpose(0, 2, 1).astype(np.float64)))[:, :3, 3]
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        assert np.all((joints >= lo - 0.02 * diag) & (joints <= hi + 0.02 * diag))
        distance, _ = tree.query(joints)
        assert np.median(distance) < 0.1 * diag  # 0.2-0.3 in a wrong frame


def test_unique_rows_match_trimesh_with_and_without_duplicates(monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    """The merge's grouping is trimesh.grouping.unique_rows(keep_order=True), bit for bit:
    distinct rows, duplicates in any order, rows equal only after rounding, and colliding
    keys (every key made equal to the z integer), which must fall back."""
    rng = np.random.default_rng(5)
    base = rng.random((20_000, 3))
    dups = np.concatenate([base, base[rng.permutation(20_000)[:7_000]]])[rng.permutation(27_000)]
    near = np.round(rng.random((5_000, 3)) * 4) / 4 + rng.standard_normal((5_000, 3)) * 1e-11
    cases = [base, dups, near, base[:1], -base * 1e3]
    for x in cases:
        want = trimesh.grouping.unique_rows(x, digits=mesh_io.MERGE_DIGITS, keep_order=True)
        got = mesh_io._unique_rows(x)
        assert np.array_equal(got[0], np.asarray(want[0], np.int64))
        assert np.array_equal(got[1], np.asarray(want[1], np.int64).reshape(-1))
    monkeypatch.setattr(mesh_io, "_MIX", np.zeros(2, np.uint64))  # key = z only: collisions
    grid = np.stack(np.meshgrid(*[np.arange(9) * 0.5] * 3), -1).reshape(-1, 3)
    x = np.concatenate([grid, grid[::3]])
    want = trimesh.grouping.unique_rows(x, digits=mesh_io.MERGE_DIGITS, keep_order=True)
    got = mesh_io._unique_rows(x)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], np.asarray(want[1]).reshape(-1))


def test_vertex_normals_where_faces_cancel_take_the_last_incident_face() -> None:
    """Area-weighted normals; a vertex whose faces cancel (a doubled, flipped sheet) gets
    the unit normal of the last face that uses it, an unused one that of face 0: the
    numbers of scattering every face onto its corners in order."""
    rng = np.random.default_rng(2)
    verts = rng.random((40, 3))
    faces = rng.integers(0, 30, (60, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                  & (faces[:, 0] != faces[:, 2])]
    faces = np.concatenate([faces, [[30, 31, 32], [30, 32, 31], [33, 34, 35]],
                            [[33, 35, 34], [35, 36, 37]]])
    cross = mesh_io._face_cross(verts, faces)
    corners = faces.reshape(-1)
    summed = np.stack([np.bincount(corners, weights=np.repeat(cross[:, k], 3), minlength=40)
                       for k in range(3)], axis=1)
    some_face = np.zeros(40, np.int64)
    some_face[corners] = np.repeat(np.arange(len(faces)), 3)
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    want = (cross / np.linalg.norm(cross, axis=1, keepdims=True))[some_face]
    ok = length[:, 0] > 0
    want[ok] = summed[ok] / length[ok]
    got = mesh_io._vertex_normals(40, faces, cross)
    assert (~ok).sum() >= 4  # 30-32 cancel, 33 and 34 cancel, 38-39 unused
    assert np.array_equal(got, want)
