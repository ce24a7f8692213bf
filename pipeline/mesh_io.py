"""Mesh loading stage: upload bytes -> one cleaned, labelled :class:`Mesh` in world space.

Loading reads only the bytes given. Every external reference (OBJ ``mtllib`` and
textures, PLY texture files, glTF buffer and image URIs) goes to :class:`RefusingResolver`,
which refuses it: OBJ/PLY materials are then skipped with the geometry kept, and a glTF
whose buffers are not self-contained (GLB chunk or ``data:`` URI) raises
:class:`ExternalReference`.

Scenes are flattened into one mesh with each node's world transform applied, except that
a skinned glTF mesh stands where its skin puts it at the bind pose, as glTF viewers draw
it (:mod:`autoragdoll.pipeline.bind_pose`): the bind matrix B of its skin, so the skin's
bind-pose joints are ``B @ inv(inverseBindMatrix)``, in the same frame.

Vertices are merged by position (seams in UV or normals do not split a body), degenerate
faces and unreferenced vertices are dropped, and connected bodies are labelled, largest
(by area) first. ``rig_mask`` keeps the bodies worth rigging, grown from the largest (or,
in a glTF whose skinned meshes all lie apart from the largest body's region, from the
largest skinned one: scenery placed beside a rigged character is not what was rigged),
with every other skinned body wherever it lies (parts of a figure a gap apart): a
body whose bounding box touches the rigged region's box is rigged when it has at least
``min_component_share`` of the largest body's area, or when it sticks out of that box
(a limb of a figure assembled from separate parts). Small bodies inside the region (eyes,
teeth, nails), bodies away from it (a prop beside the figure) and, in a glTF with a skinned
mesh, unskinned meshes hanging from a skin's joint (a helmet, a sword, a shield) are kept
but not rigged: they move rigidly with their nearest bone.
"""

from __future__ import annotations

import io
import re
import struct
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from autoragdoll.pipeline import bind_pose, draco, glb
from autoragdoll.pipeline.errors import (
    EmptyMesh,
    ExternalReference,
    InvalidGeometry,
    MeshTooLarge,
    PipelineError,
    UnreadableMesh,
    UnsupportedExtension,
    UnsupportedFormat,
)
from autoragdoll.pipeline.geometry import (
    FACE_CHUNK,
    corners,
    extent,
    is_watertight,
    row_norms,
    rows_all,
)
from autoragdoll.pipeline.options import SUPPORTED_FORMATS, PipelineOptions
from autoragdoll.pipeline.results import Mesh, frozen_array

STAGE = "mesh_loading"

# Vertices closer than 10**-MERGE_DIGITS (per coordinate) are one vertex.
MERGE_DIGITS = 8
# A face is degenerate when its area is below this fraction of the bounding-box diagonal^2.
DEGENERATE_AREA_REL = 1e-14
# A body touches the rigged region when its box is within this fraction of the largest
# body's bounding-box diagonal of the region's box.
SKINNED_SPAN = 0.6  # skinned meshes spanning this share of the box on 2 axes are the body
TOUCH_MARGIN_REL = 0.05
# up_axis="auto" picks +Z only when the Z extent is this many times both the X and the Y
# extent; otherwise +Y.
AUTO_UP_RATIO = 1.25
# Bytes of the upload that detect_format reads to sniff text formats.
SNIFF_BYTES = 65536
# Longest error detail taken from a parser's exception.
MAX_DETAIL_CHARS = 200
# Largest coordinate magnitude accepted (file units): beyond it squares and volumes of the
# mesh's extent overflow or lose all precision.
MAX_ABS_COORDINATE = 1.0e9
# A mesh never uses more than three vertices per face: declarations beyond that, for the
# allowed faces, are refused before anything is allocated.
VERTICES_PER_FACE = 3
# glTF node graphs: deepest nesting, and most node visits while counting instances.
MAX_NODE_DEPTH = 1000
MAX_NODE_VISITS = 1_000_000
# glTF extensions that compress geometry (the accessors then hold no plain data).
COMPRESSION_EXTENSIONS = ("KHR_draco_mesh_compression", "EXT_meshopt_compression",
                          "KHR_meshopt_compression")
_GLTF_COMPONENT_BYTES = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9,
                         "MAT4": 16}
_GLTF_TRIANGLES, _GLTF_STRIP, _GLTF_FAN = 4, 5, 6
_PLY_ELEMENT = re.compile(rb"^element\s+(\w+)\s+(\d+)", re.MULTILINE)

_STL_HEADER_BYTES = 84
_STL_FACE_BYTES = 50
_OFF_HEADER = re.compile(rb"\A(?:\s*#[^\n]*\n)*\s*[A-Z0-9]*OFF\b")
_OFF_COUNTS = re.compile(rb"\A(?:\s*#[^\n]*\n)*\s*[A-Z0-9]*OFF\s+(?:#[^\n]*\n\s*)*(\d+)\s+(\d+)")
_OBJ_VERTEX = re.compile(rb"^\s*v\s", re.MULTILINE)
_UP_VECTORS: dict[str, tuple[float, float, float]] = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}


class RefusingResolver(trimesh.resolvers.Resolver):
    """A trimesh resolver that refuses every asset; ``refused`` lists the names asked for."""

    def __init__(self) -> None:
        self.refused: list[str] = []

    def get(self, key: str) -> bytes:
        """Record ``key`` and refuse it."""
        self.refused.append(str(key))
        raise ExternalReference(f"external reference {str(key)!r} refused", stage=STAGE)

    def write(self, name: str, data: Any) -> None:
        """Refuse to write anything."""
        raise ExternalReference(f"refused to write {name!r}", stage=STAGE)

    def namespaced(self, namespace: str) -> RefusingResolver:
        """Every namespace refuses too."""
        return self

    def keys(self) -> list[str]:
        """No asset is available."""
        return []


@dataclass(frozen=True, slots=True)
class _Part:
    """One triangle geometry placed in world space."""

    vertices: NDArray[np.float64]  # (k, 3)
    faces: NDArray[np.int64]  # (f, 3)
    uv: NDArray[np.float64] | None  # (k, 2)
    color: NDArray[np.float64] | None  # (4,)
    attached: bool = False  # an unskinned mesh hanging from a skin's joint (a prop)
    skinned: bool = False  # a glTF skinned mesh (placed at its skin's bind pose)


# ---------------------------------------------------------------------------- public API


def load_mesh(data: bytes, *, file_type: str, options: PipelineOptions) -> Mesh:
    """Load upload bytes of ``file_type`` (one of SUPPORTED_FORMATS) into a :class:`Mesh`."""
    fmt = normalize_format(file_type)
    if len(data) == 0:
        raise EmptyMesh("upload is empty (0 bytes)", stage=STAGE)
    placements: dict[str, NDArray[np.float64]] = {}
    quantum = 0.0
    if fmt in ("glb", "gltf"):
        glb.check_self_contained(data, fmt, stage=STAGE)
        header = glb.read_json(data, fmt, stage=STAGE)
        check_gltf_extensions(header)
    check_declared_counts(data, fmt, options)
    if fmt in ("glb", "gltf"):
        draco.check_payloads(header, data, fmt, max_vertices=vertex_cap(options),
                             max_faces=options.max_faces)
        data, header, quantum = draco.decompress(data, fmt, header,
                                                 max_elements=vertex_cap(options))
    scene = _parse(_lenient_text(data, fmt), fmt)
    attached: set[str] = set()
    skinned: set[str] = set()
    if fmt in ("glb", "gltf"):
        placements = bind_pose.skinned_placements(header, data, fmt, scene)
        attached = bind_pose.attached_frames(header, scene)
        skinned = bind_pose.skinned_frames(header, scene)
    parts = _scene_parts(scene, placements, attached, skinned)
    if not parts and _sniff(data) is None:
        raise UnreadableMesh(
            f"no geometry parsed from {len(data)} bytes: not valid {fmt} data (garbage or truncated)",
            stage=STAGE,
        )
    if fmt == "off":
        _check_off_counts(data, parts)
    return _build(parts, fmt=fmt, options=options, quantum=quantum)


def to_metres(mesh: Mesh, unit_scale: float) -> Mesh:
    """The mesh with coordinates multiplied by ``unit_scale`` (metres per input unit)."""
    if unit_scale == 1.0:
        return mesh
    verts = np.asarray(mesh.vertices, np.float64) * unit_scale
    _check_finite(verts)
    return replace(mesh, vertices=frozen_array(verts, np.float64))


def load_path(path: str | Path, *, options: PipelineOptions | None = None) -> Mesh:
    """Load a mesh file, its format taken from the extension; external references refused."""
    p = Path(path)
    return load_mesh(p.read_bytes(), file_type=p.suffix, options=options or _default_options())


def _default_options() -> PipelineOptions:
    """Default options (``model_validate`` keeps mypy happy without the pydantic plugin)."""
    return PipelineOptions.model_validate({})


def normalize_format(file_type: str) -> str:
    """``".OBJ"`` -> ``"obj"``; raise UnsupportedFormat unless in SUPPORTED_FORMATS."""
    fmt = file_type.strip().lower().lstrip(".")
    if fmt not in SUPPORTED_FORMATS:
        raise UnsupportedFormat(
            f"got file type {file_type!r}; supported: {', '.join(SUPPORTED_FORMATS)}", stage=STAGE
        )
    return fmt


def detect_format(data: bytes, filename: str) -> str:
    """Format of an upload from its extension and magic bytes.

    Returns the content's format when the extension is missing or unknown, the extension's
    when the content is not recognised; raises UnsupportedFormat when they disagree or
    neither is known.
    """
    ext = Path(filename).suffix.lower().lstrip(".")
    ext_fmt = ext if ext in SUPPORTED_FORMATS else None
    content = _sniff(data)
    if ext_fmt is not None and content is not None and ext_fmt != content:
        raise UnsupportedFormat(
            f"{filename!r} has extension .{ext} but its content looks like {content}", stage=STAGE
        )
    fmt = ext_fmt or content
    if fmt is None:
        raise UnsupportedFormat(
            f"cannot tell the format of {filename!r}: extension {('.' + ext) if ext else '(none)'} "
            f"unknown and content not recognised; supported: {', '.join(SUPPORTED_FORMATS)}",
            stage=STAGE,
        )
    return fmt


# ---------------------------------------------------------------------------- sniffing


def _sniff(data: bytes) -> str | None:
    """The format the bytes look like, or None."""
    head = data[:SNIFF_BYTES]
    text = head.lstrip()
    if head.startswith(glb.MAGIC_BYTES):
        return "glb"
    if text.startswith(b"ply"):
        return "ply"
    if _OFF_HEADER.match(head):
        return "off"
    if _is_binary_stl(data):
        return "stl"
    if text.startswith(b"solid"):
        return "stl"
    if text.startswith(b"{"):
        return "gltf"
    if _OBJ_VERTEX.search(head):
        return "obj"
    return None


def _is_binary_stl(data: bytes) -> bool:
    """Size matches 84 + 50 * (triangle count in the header)."""
    if len(data) < _STL_HEADER_BYTES:
        return False
    (count,) = struct.unpack_from("<I", data, 80)
    return bool(len(data) == _STL_HEADER_BYTES + _STL_FACE_BYTES * count)


# ---------------------------------------------------------------------------- parsing


def check_declared_counts(data: bytes, fmt: str, options: PipelineOptions, *,
                          stage: str = STAGE) -> None:
    """Refuse (MeshTooLarge) a file whose declared or counted elements exceed the options'
    caps, before anything is parsed: OBJ ``v``/``f`` lines, OFF and PLY header counts, STL
    triangles, glTF accessor counts times node instances. Faces are held to ``max_faces``;
    vertices to three per allowed face (seams split vertices, the cleaned mesh is held to
    ``max_vertices`` later)."""
    max_faces = options.max_faces
    max_verts = vertex_cap(options)
    if fmt in ("gltf", "glb"):
        verts, faces = _gltf_declared(data, fmt, max_verts)
    else:
        verts, faces = _declared_elements(data, fmt)
    if faces > max_faces:
        raise MeshTooLarge(f"the {fmt} file declares {faces} faces, limit is max_faces = "
                           f"{max_faces}", stage=stage)
    if verts > max_verts:
        raise MeshTooLarge(f"the {fmt} file declares {verts} vertices, limit is "
                           f"{VERTICES_PER_FACE} per allowed face ({max_verts})", stage=stage)


def vertex_cap(options: PipelineOptions) -> int:
    """Most vertices a file may hold before cleaning: three per allowed face, at least
    ``max_vertices``."""
    return max(options.max_vertices, VERTICES_PER_FACE * options.max_faces)


def _declared_elements(data: bytes, fmt: str) -> tuple[int, int]:
    """(vertices, faces) an OBJ, OFF, PLY or STL file declares, by header or by a count of
    its lines, without decoding it."""
    if fmt == "obj":  # the parser's own rule: data lines start right after a newline
        head = data.lstrip()
        return (data.count(b"\nv ") + head.startswith(b"v "),
                data.count(b"\nf") + head.startswith(b"f"))
    if fmt == "off":
        found = _OFF_COUNTS.match(data[:SNIFF_BYTES])
        return (int(found.group(1)), int(found.group(2))) if found else (0, 0)
    if fmt == "ply":
        end = data.find(b"end_header", 0, SNIFF_BYTES)
        counts = {m.group(1): int(m.group(2)) for m in _PLY_ELEMENT.finditer(data[:max(end, 0)])}
        return counts.get(b"vertex", 0), counts.get(b"face", 0) + counts.get(b"tristrips", 0)
    if fmt == "stl":
        if _is_binary_stl(data):
            (count,) = struct.unpack_from("<I", data, 80)
            return 3 * count, count
        corners = data.count(b"vertex") + data.count(b"VERTEX")
        return corners, corners // 3
    return 0, 0


def _lenient_text(data: bytes, fmt: str) -> bytes:
    """Text formats with bytes that are not UTF-8 (a Latin-1 comment) as valid UTF-8, the
    bad bytes replaced, so the parser never guesses an encoding."""
    if fmt not in ("obj", "off", "stl") or data.isascii() or (fmt == "stl" and _is_binary_stl(data)):
        return data
    return data.decode("utf-8", errors="replace").encode("utf-8")


def check_gltf_extensions(header: Any, *, stage: str = STAGE) -> None:
    """Refuse geometry compression the pipeline cannot decode (meshopt; Draco where DracoPy
    is not installed): required by the file, or on a primitive whose positions have no plain
    data to fall back on."""
    if not isinstance(header, dict):
        return
    decodable = {draco.EXTENSION} if draco.available() else set()
    required = header.get("extensionsRequired")
    needed = [e for e in (required if isinstance(required, list) else [])
              if e in COMPRESSION_EXTENSIONS and e not in decodable]
    accessors = _list(header.get("accessors"))
    for mesh in _list(header.get("meshes")):
        for prim in _list(mesh.get("primitives") if isinstance(mesh, dict) else None):
            ext = prim.get("extensions") if isinstance(prim, dict) else None
            if isinstance(ext, dict) and draco.EXTENSION in ext:
                pos = _attr(prim, "POSITION")
                acc = accessors[pos] if pos is not None and 0 <= pos < len(accessors) else None
                if (not isinstance(acc, dict) or acc.get("bufferView") is None) \
                        and draco.EXTENSION not in decodable:
                    needed.append(draco.EXTENSION)
    if needed:
        hint = " (the Draco decoder, DracoPy, is not installed)" if draco.EXTENSION in needed else ""
        raise UnsupportedExtension(
            f"the glTF needs {', '.join(sorted(set(map(str, needed))))} (compressed geometry), "
            f"which is not supported{hint}; export it without mesh compression", stage=stage)


def _gltf_declared(data: bytes, fmt: str, max_elements: int) -> tuple[int, int]:
    """(vertices, faces) of the flattened glTF scene as declared: each mesh's POSITION and
    index accessor counts times the node paths that place it. Raises UnreadableMesh for
    accessors that overrun their buffers, MeshTooLarge for one longer than ``max_elements``
    times four (no mesh within the caps needs more), and for node graphs that never end."""
    header = glb.read_json(data, fmt, stage=STAGE)
    accessors = _list(header.get("accessors"))
    _check_accessors(header, accessors, data, fmt, max_elements)
    per_mesh = [_mesh_counts(m, accessors) for m in _list(header.get("meshes"))]
    uses = _mesh_instances(header, len(per_mesh))
    verts = sum(n * per_mesh[m][0] for m, n in uses.items())
    faces = sum(n * per_mesh[m][1] for m, n in uses.items())
    return verts, faces


def _list(value: Any) -> list[Any]:
    return value if isinstance(value, list) else []


def _index(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else None


def _attr(prim: dict[str, Any], name: str) -> int | None:
    attrs = prim.get("attributes")
    return _index(attrs.get(name)) if isinstance(attrs, dict) else None


def _count_of(accessors: list[Any], i: int | None) -> int:
    acc = accessors[i] if i is not None and i < len(accessors) else None
    count = _index(acc.get("count")) if isinstance(acc, dict) else None
    return count or 0


def _mesh_counts(mesh: Any, accessors: list[Any]) -> tuple[int, int]:
    """(vertices, triangles) one glTF mesh declares."""
    verts = faces = 0
    for prim in _list(mesh.get("primitives") if isinstance(mesh, dict) else None):
        if not isinstance(prim, dict):
            continue
        n_verts = _count_of(accessors, _attr(prim, "POSITION"))
        indices = _index(prim.get("indices"))
        n = _count_of(accessors, indices) if indices is not None else n_verts
        mode = prim.get("mode", _GLTF_TRIANGLES)
        verts += n_verts
        faces += n // 3 if mode == _GLTF_TRIANGLES else max(n - 2, 0) if mode in (
            _GLTF_STRIP, _GLTF_FAN) else 0
    return verts, faces


def _mesh_instances(header: dict[str, Any], n_meshes: int) -> dict[int, int]:
    """mesh index -> how many node paths from the scene roots place it (what flattening
    the scene makes). Refuses cyclic, too deep or exploding node graphs."""
    nodes = _list(header.get("nodes"))
    scenes = [s for s in _list(header.get("scenes")) if isinstance(s, dict)]
    if scenes:
        roots = [r for s in scenes for r in _list(s.get("nodes"))]
    else:
        children = {c for n in nodes if isinstance(n, dict) for c in _list(n.get("children"))}
        roots = [i for i in range(len(nodes)) if i not in children]
    uses: dict[int, int] = {}
    stack = [(r, 0) for r in roots]
    visits = 0
    while stack:
        i, depth = stack.pop()
        node = nodes[i] if _index(i) is not None and i < len(nodes) else None
        if not isinstance(node, dict):
            continue
        visits += 1
        if depth > MAX_NODE_DEPTH or visits > MAX_NODE_VISITS:
            raise UnreadableMesh(
                f"the glTF node graph is cyclic or too large (over {MAX_NODE_DEPTH} levels or "
                f"{MAX_NODE_VISITS} node paths)", stage=STAGE)
        mesh = _index(node.get("mesh"))
        if mesh is not None and mesh < n_meshes:
            uses[mesh] = uses.get(mesh, 0) + 1
        stack.extend((c, depth + 1) for c in _list(node.get("children")))
    return uses


def _check_accessors(header: dict[str, Any], accessors: list[Any], data: bytes, fmt: str,
                     max_elements: int) -> None:
    """Every accessor fits its bufferView, every bufferView its buffer, and the GLB's
    buffer its BIN chunk; no accessor is longer than any allowed mesh could need."""
    views = _list(header.get("bufferViews"))
    buffers = _list(header.get("buffers"))
    sizes = [_buffer_bytes(b, i, data, fmt) for i, b in enumerate(buffers)]
    for i, view in enumerate(views):
        if not isinstance(view, dict):
            continue
        buf, length = _index(view.get("buffer")), _index(view.get("byteLength")) or 0
        end = (_index(view.get("byteOffset")) or 0) + length
        if buf is None or buf >= len(sizes) or (sizes[buf] is not None and end > (sizes[buf] or 0)):
            raise UnreadableMesh(f"glTF bufferView {i} ends at byte {end}, past its buffer",
                                 stage=STAGE)
    for i, acc in enumerate(accessors):
        if not isinstance(acc, dict):
            continue
        count = _index(acc.get("count")) or 0
        if count > 4 * max_elements:
            raise MeshTooLarge(f"glTF accessor {i} declares {count} elements, more than any "
                               f"mesh within the limits needs ({4 * max_elements})", stage=STAGE)
        view_i = _index(acc.get("bufferView"))
        view = views[view_i] if view_i is not None and view_i < len(views) else None
        if not isinstance(view, dict) or count == 0:
            continue
        elem = _GLTF_COMPONENT_BYTES.get(_index(acc.get("componentType")) or 0, 4) * \
            _GLTF_TYPE_COMPONENTS.get(str(acc.get("type")), 1)
        stride = _index(view.get("byteStride")) or elem
        need = (_index(acc.get("byteOffset")) or 0) + stride * (count - 1) + elem
        if need > (_index(view.get("byteLength")) or 0):
            raise UnreadableMesh(f"glTF accessor {i} needs {need} bytes of bufferView {view_i}, "
                                 f"which has {view.get('byteLength')}", stage=STAGE)


def _buffer_bytes(buf: Any, i: int, data: bytes, fmt: str) -> int | None:
    """The checked length of glTF buffer ``i`` (None: not checkable here). A declared length
    longer than the bytes that hold it (GLB BIN chunk, data: URI) is refused."""
    if not isinstance(buf, dict):
        return None
    declared = _index(buf.get("byteLength")) or 0
    uri = buf.get("uri")
    if isinstance(uri, str) and uri.startswith("data:"):
        payload = len(uri) - uri.find(",") - 1
        held = payload * 3 // 4
    elif uri is None and fmt == "glb" and i == 0:
        held = _glb_bin_length(data)
    else:
        return None
    if declared > held:
        raise UnreadableMesh(f"glTF buffer {i} declares {declared} bytes but holds {held}",
                             stage=STAGE)
    return declared


def _glb_bin_length(data: bytes) -> int:
    """Length of a GLB's BIN chunk as it is in the file (declared, clipped to the bytes)."""
    (json_len,) = struct.unpack_from("<I", data, glb.HEADER_BYTES)
    start = glb.HEADER_BYTES + glb.CHUNK_HEADER_BYTES + json_len
    if start + glb.CHUNK_HEADER_BYTES > len(data):
        return 0
    length, kind = struct.unpack_from("<II", data, start)
    if kind != glb.CHUNK_BIN:
        return 0
    held = len(data) - start - glb.CHUNK_HEADER_BYTES
    if length > held:
        raise UnreadableMesh(f"GLB BIN chunk declares {length} bytes but the file holds {held}",
                             stage=STAGE)
    return int(length)


def _check_off_counts(data: bytes, parts: list[_Part]) -> None:
    """Raise UnreadableMesh when an OFF file holds fewer vertices or faces than declared."""
    found = _OFF_COUNTS.match(data[:SNIFF_BYTES])
    if found is None:
        return
    n_verts, n_faces = int(found.group(1)), int(found.group(2))
    got_verts = sum(len(p.vertices) for p in parts)
    got_faces = sum(len(p.faces) for p in parts)
    if got_verts < n_verts or got_faces < n_faces:
        raise UnreadableMesh(
            f"truncated off: header declares {n_verts} vertices and {n_faces} faces, "
            f"read {got_verts} and {got_faces} triangles", stage=STAGE,
        )


def _parse(data: bytes, fmt: str) -> trimesh.Scene:
    """trimesh's parse of the bytes with every reference refused; typed errors on failure."""
    try:
        return trimesh.load_scene(
            io.BytesIO(data), file_type=fmt, resolver=RefusingResolver(), process=False
        )
    except PipelineError:
        raise
    except Exception as exc:  # trimesh raises many kinds on bad input
        raise UnreadableMesh(f"cannot parse {fmt} data: {_one_line(exc)}", stage=STAGE) from exc


def _one_line(exc: BaseException) -> str:
    """``TypeName: first line of message``, bounded in length."""
    lines = str(exc).strip().splitlines()
    msg = f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__
    return msg[:MAX_DETAIL_CHARS]


def _scene_parts(scene: trimesh.Scene, placements: dict[str, NDArray[np.float64]],
                 attached: AbstractSet[str] = frozenset(),
                 skinned: AbstractSet[str] = frozenset()) -> list[_Part]:
    """Every triangle geometry of the scene placed by its node's world transform, or by
    ``placements`` (frame -> world matrix: a skinned mesh's bind matrix); the frames in
    ``attached`` are props, those in ``skinned`` skinned meshes."""
    parts: list[_Part] = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geom = scene.geometry.get(name)
        if isinstance(geom, trimesh.Trimesh):
            placed = placements.get(node, transform)
            parts += [replace(p, attached=str(node) in attached,
                              skinned=str(node) in skinned)
                      for p in _geometry_parts(geom, np.asarray(placed, np.float64))]
    return parts


def _geometry_parts(geom: trimesh.Trimesh, transform: NDArray[np.float64]) -> list[_Part]:
    """The mesh as a world-space part; [] without faces (points, lines)."""
    faces = np.asarray(geom.faces, np.int64).reshape(-1, 3)
    verts = np.asarray(geom.vertices, np.float64).reshape(-1, 3)
    if len(faces) == 0:
        return []
    if faces.min() < 0 or faces.max() >= len(verts):
        raise UnreadableMesh(
            f"face index out of range: got {int(faces.min())}..{int(faces.max())} "
            f"for {len(verts)} vertices", stage=STAGE,
        )
    with np.errstate(invalid="ignore", over="ignore"):  # NaN input is reported by _build
        verts = verts @ transform[:3, :3].T + transform[:3, 3]
    if np.linalg.det(transform[:3, :3]) < 0:
        faces = faces[:, ::-1]
    return [_Part(verts, faces, _uv(geom), _base_color(geom))]


def _uv(geom: trimesh.Trimesh) -> NDArray[np.float64] | None:
    """(k, 2) texture coordinates, when the geometry has one per vertex."""
    uv = getattr(geom.visual, "uv", None)
    if uv is None:
        return None
    uv = np.asarray(uv, np.float64)
    return uv if uv.shape == (len(geom.vertices), 2) else None


def _base_color(geom: trimesh.Trimesh) -> NDArray[np.float64] | None:
    """glTF PBR ``baseColorFactor`` as RGBA in [0, 1]; OBJ materials are never loaded."""
    material = getattr(geom.visual, "material", None)
    factor = getattr(material, "baseColorFactor", None)
    if not isinstance(material, trimesh.visual.material.PBRMaterial) or factor is None:
        return None
    rgba = np.asarray(factor, np.float64).reshape(-1)[:4]
    if np.issubdtype(np.asarray(factor).dtype, np.integer):
        rgba = rgba / 255.0
    if len(rgba) == 3:
        rgba = np.append(rgba, 1.0)
    return np.clip(rgba, 0.0, 1.0)


# ---------------------------------------------------------------------------- building


def _build(parts: list[_Part], *, fmt: str, options: PipelineOptions,
           quantum: float = 0.0) -> Mesh:
    """Concatenate, validate, clean and label the parts into a frozen Mesh. ``quantum`` > 0
    (quantized geometry: Draco) also welds vertices within that share of the largest part's
    size, as the seams between separately quantized parts need."""
    if not parts:
        raise EmptyMesh("no triangle geometry found (points or lines only, or nothing)",
                        stage=STAGE)
    verts, faces, uv = _concatenate(parts)
    prop_face = np.repeat([p.attached for p in parts], [len(p.faces) for p in parts])
    skin_face = np.repeat([p.skinned for p in parts], [len(p.faces) for p in parts])
    _check_finite(verts)
    verts, faces, uv = _merge_by_position(verts, faces, uv)
    if quantum > 0.0:
        verts, faces, uv = _weld(verts, faces, uv, quantum * _largest_extent(parts))
    cross = _face_cross(verts, faces)
    double_area = row_norms(cross)
    keep = _nondegenerate(verts, faces, double_area)
    if not keep.any():
        raise EmptyMesh("every face is degenerate (zero area)", stage=STAGE)
    if not keep.all():
        faces, cross, double_area = faces[keep], cross[keep], double_area[keep]
        prop_face, skin_face = prop_face[keep], skin_face[keep]
    verts, faces, uv = _drop_unreferenced(verts, faces, uv)
    _check_limits(len(verts), len(faces), options)
    component, areas = _components(len(verts), faces, 0.5 * double_area)
    body_faces = np.bincount(component[faces[:, 0]], weights=~prop_face, minlength=len(areas))
    props = body_faces == 0
    if props.any() and not _spans_figure(verts, faces[~prop_face]):
        props[:] = False  # a robot of rigid parts on bones: its attached meshes are its body
    skinned = np.bincount(component[faces[:, 0]], weights=skin_face, minlength=len(areas)) > 0
    rig_mask = _rig_mask(verts, component, areas, options.min_component_share, props=props,
                         skinned=skinned)
    return Mesh(
        vertices=frozen_array(verts, np.float64),
        faces=frozen_array(faces, np.int64),
        normals=frozen_array(_vertex_normals(len(verts), faces, cross), np.float64),
        uv=None if uv is None else frozen_array(uv, np.float64),
        color=_main_color(parts),
        component=frozen_array(component, np.int64),
        rig_mask=frozen_array(rig_mask, np.bool_),
        up=frozen_array(_up_vector(options.up_axis, fmt, verts[rig_mask]), np.float64),
        source_format=fmt,
        watertight=is_watertight(len(verts), faces),
    )


def _concatenate(
    parts: list[_Part],
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64] | None]:
    """Stack parts; uv only when every part has it."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    verts = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=True)])
    uvs = [p.uv for p in parts if p.uv is not None]
    uv = np.concatenate(uvs) if len(uvs) == len(parts) else None
    return verts, faces, uv


def _check_finite(verts: NDArray[np.float64]) -> None:
    """Refuse NaN, infinite, and absurdly large coordinates (|x| > MAX_ABS_COORDINATE)."""
    bad = ~rows_all(np.isfinite(verts))
    if bad.any():
        raise InvalidGeometry(
            f"{int(bad.sum())} of {len(verts)} vertices have NaN or infinite coordinates "
            f"(first at index {int(np.flatnonzero(bad)[0])})", stage=STAGE,
        )
    biggest = float(np.abs(verts).max()) if len(verts) else 0.0
    if biggest > MAX_ABS_COORDINATE:
        raise InvalidGeometry(
            f"coordinates reach {biggest:.3g}; the limit is {MAX_ABS_COORDINATE:.0e} in "
            "absolute value (rescale the mesh, or set unit_scale)", stage=STAGE,
        )


def _merge_by_position(
    verts: NDArray[np.float64], faces: NDArray[np.int64], uv: NDArray[np.float64] | None
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64] | None]:
    """One vertex per distinct position (the first one's uv is kept)."""
    unique, inverse = _unique_rows(verts)
    return verts[unique], inverse[faces], None if uv is None else uv[unique]


def _weld(verts: NDArray[np.float64], faces: NDArray[np.int64], uv: NDArray[np.float64] | None,
          tolerance: float) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64] | None]:
    """One vertex per cluster of vertices within ``tolerance`` of each other (the first
    one's position and uv are kept)."""
    pairs = cKDTree(verts).query_pairs(tolerance, output_type="ndarray")
    if not len(pairs):
        return verts, faces, uv
    n = len(verts)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    _, first, inverse = np.unique(label, return_index=True, return_inverse=True)
    return verts[first], inverse[faces], None if uv is None else uv[first]


def _largest_extent(parts: list[_Part]) -> float:
    """The largest bounding-box side of any part."""
    return max(float(np.ptp(p.vertices, axis=0).max()) for p in parts if len(p.vertices))


_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F], np.uint64)  # odd multipliers


def _unique_rows(verts: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """trimesh.grouping.unique_rows(verts, digits=MERGE_DIGITS, keep_order=True): the first
    row of each distinct rounded position, in order, and each row's index among them.

    The rounded rows (trimesh's own rounding) are grouped by one sort of a 64-bit mix of
    their three integers, each group checked to hold one position; a mix shared by two
    positions (never seen) falls back to trimesh's sort of the rows themselves.
    """
    n = len(verts)
    rows = trimesh.grouping.float_to_int(verts, digits=MERGE_DIGITS)
    if n == 0 or rows.ndim != 2 or rows.shape[1] != 3:
        return _trimesh_unique_rows(verts)
    u = np.ascontiguousarray(rows, np.int64).view(np.uint64)
    with np.errstate(over="ignore"):  # a polynomial in the row's integers, modulo 2**64
        key = ((u[:, 0] * _MIX[0] + u[:, 1]) * _MIX[1] + u[:, 2]).view(np.int64)
    perm = np.argsort(key)
    sk = key[perm]
    start = np.concatenate([[True], sk[1:] != sk[:-1]])
    starts = np.flatnonzero(start)
    if len(starts) == n:  # every position distinct
        return np.arange(n, dtype=np.int64), np.arange(n, dtype=np.int64)
    group = np.cumsum(start) - 1  # group of each sorted row
    later = np.flatnonzero(~start)  # sorted rows after their group's first: same position?
    a, b = perm[later], perm[starts[group[later]]]
    if not all(np.array_equal(rows[a, k], rows[b, k]) for k in range(rows.shape[1])):
        return _trimesh_unique_rows(verts)
    first = np.minimum.reduceat(perm, starts)  # first occurrence of each group
    order = np.argsort(first)
    rank = np.empty(len(first), np.int64)
    rank[order] = np.arange(len(first))
    inverse = np.empty(n, np.int64)
    inverse[perm] = rank[group]
    return np.asarray(first[order], np.int64), inverse


def _trimesh_unique_rows(verts: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    unique, inverse = trimesh.grouping.unique_rows(verts, digits=MERGE_DIGITS, keep_order=True)
    return np.asarray(unique, np.int64), np.asarray(inverse, np.int64).reshape(-1)


def _face_cross(verts: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.float64]:
    """(m, 3) edge cross products: face normal times twice the face area (the products
    and differences of ``cross_rows``, from one contiguous array per corner and coordinate)."""
    out = np.empty((len(faces), 3))
    for lo in range(0, len(faces), FACE_CHUNK):  # blocks of faces: the same numbers
        c0, c1, c2 = corners(verts, faces[lo:lo + FACE_CHUNK])
        a = [c1[k] - c0[k] for k in range(3)]
        b = [c2[k] - c0[k] for k in range(3)]
        block = out[lo:lo + FACE_CHUNK]
        block[:, 0] = a[1] * b[2] - a[2] * b[1]
        block[:, 1] = a[2] * b[0] - a[0] * b[2]
        block[:, 2] = a[0] * b[1] - a[1] * b[0]
    return out


def _nondegenerate(
    verts: NDArray[np.float64], faces: NDArray[np.int64], double_area: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """(m,) faces with three distinct corners and non-negligible area (``double_area``:
    the lengths of their edge cross products)."""
    distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    diag2 = float(np.sum(extent(verts) ** 2))
    big = double_area > 2.0 * DEGENERATE_AREA_REL * diag2
    return np.asarray(distinct & big, np.bool_)


def _drop_unreferenced(
    verts: NDArray[np.float64], faces: NDArray[np.int64], uv: NDArray[np.float64] | None
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64] | None]:
    used = np.bincount(faces.reshape(-1), minlength=len(verts)) > 0
    if used.all():  # nothing to drop
        return verts, np.asarray(faces, np.int64), uv
    remap = np.cumsum(used) - 1
    return verts[used], remap[faces].astype(np.int64), None if uv is None else uv[used]


def _vertex_normals(
    n: int, faces: NDArray[np.int64], cross: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(n, 3) unit area-weighted vertex normals (an incident face's normal where they cancel)."""
    corners = faces.reshape(-1)
    summed: NDArray[np.float64] = np.stack(
        [np.bincount(corners, weights=np.repeat(cross[:, k], 3), minlength=n) for k in range(3)],
        axis=1,
    )
    length = row_norms(summed)[:, None]
    ok = length[:, 0] > 0.0
    out = summed / np.where(ok[:, None], length, 1.0)
    bad = np.flatnonzero(~ok)
    if len(bad):  # the last incident face's unit normal (0 for an unreferenced vertex)
        at = np.flatnonzero(~ok[corners])
        some_face = np.zeros(n, np.int64)
        np.maximum.at(some_face, corners[at], at // 3)
        f = some_face[bad]
        out[bad] = cross[f] / row_norms(cross[f])[:, None]
    return np.asarray(out, np.float64)


def _check_limits(n_verts: int, n_faces: int, options: PipelineOptions) -> None:
    if n_verts > options.max_vertices:
        raise MeshTooLarge(
            f"got {n_verts} vertices, limit is max_vertices = {options.max_vertices}", stage=STAGE
        )
    if n_faces > options.max_faces:
        raise MeshTooLarge(
            f"got {n_faces} faces, limit is max_faces = {options.max_faces}", stage=STAGE
        )


def _components(
    n: int, faces: NDArray[np.int64], face_area: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Per-vertex body label (0 = largest area) and each body's surface area."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])  # (2, 0) joins nothing new
    graph = coo_matrix((np.ones(len(edges), np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, labels = connected_components(graph, directed=False)
    raw = np.asarray(labels, np.int64)
    area = np.bincount(raw[faces[:, 0]], weights=face_area, minlength=count)
    order = np.argsort(-area, kind="stable")
    rank = np.zeros(count, np.int64)
    rank[order] = np.arange(count)
    return rank[raw].astype(np.int64), np.asarray(area[order], np.float64)


def _component_boxes(
    verts: NDArray[np.float64], component: NDArray[np.int64], count: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(c, 3) min and max corners of each body's bounding box."""
    order = np.argsort(component, kind="stable")
    starts = np.searchsorted(component[order], np.arange(count))
    sorted_verts = verts[order]
    return (np.minimum.reduceat(sorted_verts, starts, axis=0),
            np.maximum.reduceat(sorted_verts, starts, axis=0))


def _spans_figure(verts: NDArray[np.float64], faces: NDArray[np.int64]) -> bool:
    """True when ``faces`` (a glTF's skinned meshes) span the whole mesh's box along at least
    two of its three axes by ``SKINNED_SPAN``: a skinned body, and what hangs rigidly from its
    bones is carried by it."""
    if len(faces) == 0:
        return False
    mark = np.zeros(len(verts), np.bool_)
    mark[faces.reshape(-1)] = True
    used = verts[mark]
    whole = np.maximum(np.ptp(verts, axis=0), 1e-12)
    return bool(np.median(np.ptp(used, axis=0) / whole) >= SKINNED_SPAN)


def _rig_mask(
    verts: NDArray[np.float64], component: NDArray[np.int64], areas: NDArray[np.float64],
    min_share: float, props: NDArray[np.bool_] | None = None,
    skinned: NDArray[np.bool_] | None = None,
) -> NDArray[np.bool_]:
    """Vertices of the bodies to rig, grown from the largest body that is not a prop; where
    every one of the ``skinned`` bodies (per body: holds a glTF skinned mesh) lies apart
    from that region, grown again from the largest of those: what the artist rigged, not
    scenery beside it. Once the region holds a skinned body, every other skinned body
    joins it wherever it lies (a drone's wing plates a gap apart from its hull), and the
    region grows on from there.

    A body joins when its box touches the rigged region (the union box of the bodies
    chosen so far, grown by a margin) and it is either big (area >= ``min_share`` of the
    first body's) or sticks out of that region (a limb of a figure built from separate
    parts). Small bodies inside the region (eyes, teeth, nails), bodies apart from it
    (props lying beside the figure) and ``props`` (per body: meshes a glTF hangs rigidly
    from a bone) are not rigged, unless every body is a prop.
    """
    lo, hi = _component_boxes(verts, component, len(areas))
    free = np.ones(len(areas), np.bool_) if props is None or props.all() else ~props
    first = int(np.flatnonzero(free)[0])
    linked = np.zeros(len(areas), np.bool_) if skinned is None else skinned & free
    chosen = _grown(lo, hi, areas, free, first, min_share)
    if skinned is not None and (free & skinned).any():
        margin = TOUCH_MARGIN_REL * float(np.linalg.norm(hi[first] - lo[first]))
        near = np.all((lo <= hi[chosen].max(axis=0) + margin)
                      & (hi >= lo[chosen].min(axis=0) - margin), axis=1)
        if not (near & free & skinned).any():  # every skinned body lies apart from it
            first = int(np.flatnonzero(free & skinned)[0])
            chosen = _grown(lo, hi, areas, free, first, min_share)
        if chosen[linked].any():  # the rest of the skin's bodies, wherever they lie
            chosen = _grown(lo, hi, areas, free, first, min_share, linked)
    return chosen[component]


def _grown(lo: NDArray[np.float64], hi: NDArray[np.float64], areas: NDArray[np.float64],
           free: NDArray[np.bool_], first: int, min_share: float,
           linked: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
    """Per body: rigged, growing from body ``first`` (see :func:`_rig_mask`); ``linked``
    bodies apart from the region, once it has stopped growing, join it wherever they lie."""
    margin = TOUCH_MARGIN_REL * float(np.linalg.norm(hi[first] - lo[first]))
    big = (areas >= min_share * areas[first]) & free
    chosen = np.zeros(len(areas), np.bool_)
    chosen[first] = True
    while True:
        region_lo = lo[chosen].min(axis=0) - margin
        region_hi = hi[chosen].max(axis=0) + margin
        touching = np.all((lo <= region_hi) & (hi >= region_lo), axis=1)
        sticks_out = np.any((lo < region_lo) | (hi > region_hi), axis=1)
        new = touching & (big | sticks_out) & free & ~chosen
        if not new.any() and linked is not None:  # the linked bodies apart from the region
            new = linked & ~touching & ~chosen
        if not new.any():
            return chosen
        chosen |= new


def _main_color(parts: list[_Part]) -> NDArray[np.float64] | None:
    """Base colour of the part with the most faces that has one."""
    coloured = [p for p in parts if p.color is not None]
    if not coloured:
        return None
    best = max(coloured, key=lambda p: len(p.faces))
    return frozen_array(best.color, np.float64)  # type: ignore[no-any-return]


def _up_vector(up_axis: str, fmt: str, rigged: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit up vector: the option's axis; for "auto", +Y (always for glTF) unless Z is
    clearly the longest extent of the rigged bodies."""
    if up_axis != "auto":
        return np.array(_UP_VECTORS[up_axis], np.float64)
    if fmt not in ("glb", "gltf"):
        ext = np.ptp(rigged, axis=0)
        if ext[2] >= AUTO_UP_RATIO * max(ext[0], ext[1]):
            return np.array(_UP_VECTORS["+z"], np.float64)
    return np.array(_UP_VECTORS["+y"], np.float64)
