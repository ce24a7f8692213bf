"""Rigged binary glTF (GLB): skinned mesh, joint hierarchy, test animation, physics ragdoll.

Frame and units: glTF is +Y up, in metres. The input's up (``mesh.up``) is rotated onto +Y
in the data itself (vertices, normals, joints, bodies), so no root node carries a
rotation and the inverse bind matrices are pure translations. Lengths are kept as they
are: an OBJ does not say its units, and glTF consumers read them as metres.

Skeleton: one node per joint, translated relative to its parent with identity rest
rotation; ``skin.skeleton`` is the root joint; the skinned mesh node sits at the scene
root beside the joint tree.

Ragdoll (drafts ``KHR_physics_rigid_bodies`` + ``KHR_implicit_shapes``, listed in
``extensionsUsed`` only, so viewers that do not know them still load the file): each
body's ``motion`` (mass, principal inertia, centre of mass and inertia orientation in the
joint's frame) is on its skin joint's node, so an engine simulating the file moves the
joints and the skinned mesh follows the ragdoll; a joint without a body of its own moves
with the nearest ancestor that has one. Under the joint node, a frame node at the body's
centre and orientation holds the collider (a child node) and the body's constraint
attachment nodes. (When the test animation plays, glTF gives animations priority: the
waved limbs follow it instead of the simulation.) Capsule, box and
sphere map directly (capsule ``height`` is the distance between the cap centres). The
drafts have no ellipsoid and leave non-uniform scale of shapes undefined, so an ellipsoid
is exported as the capsule along its longest radius whose radius is the larger of the two
others (a sphere when all radii are equal). Each constraint is a pair of attachment
nodes, one under each body, whose X axis is the twist axis and Y, Z the two swing axes;
the joint pins them together and limits rotation about X, Y, Z by the twist span and the
two swing spans. Pairs in ``disabled_collisions`` get collision filters. Damping, which
the draft has no field for, is stored in the motion node's ``extras``.

The same ragdoll is also written as ``OMI_physics_body`` (motion ``dynamic``, collider),
``OMI_physics_shape`` and ``OMI_physics_joint`` on the same nodes, for engines that read
the OMI drafts instead of KHR (Godot 4); all five extensions are in ``extensionsUsed`` only.

The output is deterministic: same input, same bytes.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import pygltflib as g
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from autoragdoll.pipeline import geometry, glb
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import (
    F64,
    Body,
    Constraint,
    LoopConstraint,
    Mesh,
    PhysicsPreview,
    Ragdoll,
    Skeleton,
    SkinWeights,
)

KHR_EXTENSIONS: tuple[str, ...] = ("KHR_implicit_shapes", "KHR_physics_rigid_bodies")
# The same ragdoll for engines that read the OMI drafts (Godot 4).
OMI_EXTENSIONS: tuple[str, ...] = ("OMI_physics_body", "OMI_physics_joint", "OMI_physics_shape")
PHYSICS_EXTENSIONS: tuple[str, ...] = KHR_EXTENSIONS + OMI_EXTENSIONS
GENERATOR = "autoragdoll"
DEFAULT_BASE_COLOR = (0.8, 0.8, 0.8, 1.0)
ALIGN = 4  # byte alignment of buffer views and GLB chunks
MAX_UBYTE_JOINTS = 255
ANIMATION_SECONDS = 2.0
ANIMATION_KEYS = 17  # keyframes of one loop, first and last equal
WAVE_AMPLITUDE = math.radians(30.0)
VIEW_AXIS = (0.0, 0.0, 1.0)  # glTF front: viewers look at the model along -Z
UP = np.array([0.0, 1.0, 0.0])
PARALLEL_TOL = 1e-6  # vectors this close to (anti)parallel are treated as such
MIN_SHAPE_SIZE = 1e-9  # smallest extent a collider shape may have (degenerate shapes are invalid)



@dataclass(frozen=True, slots=True)
class MeshArrays:
    """The skinned mesh's glTF vertex attributes and indices (rigged.glb and preview.glb
    carry the same ones): positions and unit normals in the glTF frame, uv (v down),
    four joints and float32 weights per vertex, and the triangle indices."""

    positions: NDArray[np.float32]
    normals: NDArray[np.float32]
    uv: NDArray[np.float32] | None
    joints: NDArray[Any]
    weights: NDArray[np.float32]
    indices: NDArray[Any]


def mesh_arrays(mesh: Mesh, skel: Skeleton, skin: SkinWeights) -> MeshArrays:
    """The glTF arrays of ``mesh`` skinned to ``skel`` by ``skin``."""
    rot = up_rotation(np.asarray(mesh.up, np.float64))
    verts = (np.asarray(mesh.vertices, np.float64) @ rot.T).astype(np.float32)
    uv = None
    if mesh.uv is not None:
        uv64 = np.asarray(mesh.uv, np.float64).copy()
        uv64[:, 1] = 1.0 - uv64[:, 1]  # OBJ/trimesh v points up, glTF v points down
        uv = uv64.astype(np.float32)
    joint_type = np.uint8 if len(skel.names) <= MAX_UBYTE_JOINTS else np.uint16
    joints64, weights = float32_weights(np.asarray(skin.joints, np.int64), skin.weights)
    index_type = np.uint16 if len(verts) < np.iinfo(np.uint16).max else np.uint32
    return MeshArrays(
        positions=verts, normals=_unit_normals(mesh.normals, rot), uv=uv,
        joints=joints64.astype(joint_type), weights=weights,
        indices=np.asarray(mesh.faces, np.int64).reshape(-1).astype(index_type))


def export_glb(
    mesh: Mesh, skel: Skeleton, skin: SkinWeights, doll: Ragdoll, *, options: PipelineOptions,
    arrays: MeshArrays | None = None,
) -> bytes:
    """The rigged GLB of ``mesh`` skinned to ``skel`` by ``skin``, with ``doll`` embedded;
    ``arrays`` are :func:`mesh_arrays` of the same, when already made."""
    rot = up_rotation(np.asarray(mesh.up, np.float64))
    doc = _Document()
    positions = np.asarray(skel.positions, np.float64) @ rot.T
    joint_nodes = _add_skeleton(doc, skel, positions)
    _add_mesh(doc, mesh, arrays or mesh_arrays(mesh, skel, skin), joint_nodes, positions)
    if doll.bodies:
        _add_ragdoll(doc, doll, rot, joint_nodes, positions)
    if options.test_animation:
        _add_animation(doc, skel, positions, joint_nodes)
    return doc.to_glb()


# ---------------------------------------------------------------- frames


def up_rotation(up: F64) -> F64:
    """(3, 3) rotation taking unit vector ``up`` onto +Y by the smallest angle."""
    u = up / max(float(np.linalg.norm(up)), np.finfo(float).tiny)
    c = float(u @ UP)
    if c > 1.0 - PARALLEL_TOL:
        return np.eye(3)
    if c < -1.0 + PARALLEL_TOL:
        return np.diag([1.0, -1.0, -1.0])  # half turn about X
    axis = np.cross(u, UP)
    angle = math.atan2(float(np.linalg.norm(axis)), c)
    return np.asarray(Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix())


def _quats_of_matrices(ms: F64) -> list[list[float]]:
    """[x, y, z, w] of each (3, 3) rotation of ``ms``, unit, w >= 0 (one scipy call; each
    row normalised by its own norm as np.linalg.norm takes it)."""
    if len(ms) == 0:
        return []
    out = []
    for q in np.asarray(Rotation.from_matrix(np.asarray(ms, np.float64)).as_quat(), np.float64):
        q = q / math.sqrt(float(q.dot(q)))
        out.append([float(x) for x in (q if q[3] >= 0.0 else -q)])
    return out


def compose_quats(p: F64, q: F64) -> F64:
    """(n, 4) xyzw products p q of quaternions (either one may be a single (4,)), by scipy's
    own formula and order of operations (its Rotation product, without its per-rotation
    overhead); not normalised (Rotation.from_quat normalises, as the product does)."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    px, py, pz, pw = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    cx, cy, cz = py * qz - pz * qy, pz * qx - px * qz, px * qy - py * qx
    return np.stack([pw * qx + qw * px + cx, pw * qy + qw * py + cy, pw * qz + qw * pz + cz,
                     pw * qw - px * qx - py * qy - pz * qz], axis=-1)


def _matrices_of_quats(qs: F64) -> F64:
    """(n, 3, 3) rotation matrices of (n, 4) xyzw quaternions (one scipy call)."""
    return np.asarray(Rotation.from_quat(np.asarray(qs, np.float64).reshape(-1, 4)).as_matrix())


def _floats(a: Any) -> list[float]:
    return [float(x) for x in np.asarray(a, np.float64).ravel()]


# ---------------------------------------------------------------- document and buffer


@dataclass
class _Document:
    """A glTF document under construction with its one binary buffer."""

    gltf: g.GLTF2 = field(default_factory=lambda: g.GLTF2(
        asset=g.Asset(version="2.0", generator=GENERATOR), scene=0, scenes=[g.Scene(nodes=[])]))
    blob: bytearray = field(default_factory=bytearray)

    def view(self, data: bytes | memoryview, *, target: int | None = None,
             stride: int | None = None) -> int:
        """Append ``data`` as a 4-byte aligned buffer view; return its index."""
        self.blob.extend(b"\0" * (-len(self.blob) % ALIGN))
        self.gltf.bufferViews.append(g.BufferView(
            buffer=0, byteOffset=len(self.blob), byteLength=len(data), target=target,
            byteStride=stride))
        self.blob.extend(data)
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: NDArray[Any], *, kind: str, target: int | None = None,
                 vertex_attribute: bool = False, bounds: bool = False) -> int:
        """Store ``array`` (rows = elements) tightly packed; return the accessor index."""
        array = np.ascontiguousarray(array)
        component = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint8): g.UNSIGNED_BYTE,
                     np.dtype(np.uint16): g.UNSIGNED_SHORT, np.dtype(np.uint32): g.UNSIGNED_INT}
        stride = array.itemsize * (array.shape[1] if array.ndim > 1 else 1)
        data = array.data.cast("B") if array.size else b""  # the array's bytes, not a copy
        view = self.view(data, target=target, stride=stride if vertex_attribute else None)
        acc = g.Accessor(bufferView=view, byteOffset=0, componentType=component[array.dtype],
                         count=int(array.shape[0]), type=kind)
        if bounds:
            flat = array.reshape(len(array), -1)
            lo, hi = geometry.bounds(flat)
            acc.min, acc.max = _floats(lo), _floats(hi)
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1

    def node(self, node: g.Node, parent: int | None) -> int:
        """Add ``node`` under ``parent`` (None: a scene root); return its index."""
        self.gltf.nodes.append(node)
        index = len(self.gltf.nodes) - 1
        if parent is None:
            self.gltf.scenes[0].nodes.append(index)
        else:
            self.gltf.nodes[parent].children.append(index)
        return index

    def to_glb(self) -> bytes:
        """The GLB container: header, JSON chunk (space padded), BIN chunk (zero padded)."""
        self.blob.extend(b"\0" * (-len(self.blob) % ALIGN))
        self.gltf.buffers = [g.Buffer(byteLength=len(self.blob))]
        return glb.pack(gltf_json(self.gltf), self.blob)


def gltf_json(doc: g.GLTF2) -> bytes:
    """``doc.gltf_to_json(separators=(",", ":"), indent=None)`` in UTF-8, the same bytes:
    pygltflib's dict of the document (:func:`_plain`), its empty keys deleted and its JSON
    encoding, without the deep copies its own ``asdict`` makes of every value."""
    data = g.delete_empty_keys(_plain(doc))
    return json.dumps(data, cls=g.JsonEncoder, default=g.json_serial, allow_nan=False,
                      skipkeys=True, separators=(",", ":"), indent=None).encode("utf-8")


_FIELDS: dict[type, tuple[str, ...]] = {}  # each glTF dataclass's field names
_SCALARS = frozenset({int, float, str, bool, type(None)})  # deepcopy returns these as they are


def _plain(obj: Any) -> Any:
    """pygltflib's ``_asdict_inner`` (dataclasses to dicts, Attributes to their ``__dict__``,
    lists and dicts rebuilt), copying only leaves that are not immutable scalars."""
    kind = type(obj)
    if kind in _SCALARS:
        return obj
    if kind is list:
        return [v if type(v) in _SCALARS else _plain(v) for v in obj]
    if kind is dict:
        return {k if type(k) in _SCALARS else _plain(k): v if type(v) in _SCALARS else _plain(v)
                for k, v in obj.items()}
    if kind is g.Attributes:
        return copy.deepcopy(obj.__dict__)
    names = _FIELDS.get(kind)
    if names is None and hasattr(kind, "__dataclass_fields__"):
        names = _FIELDS[kind] = tuple(f.name for f in fields(obj))
    if names is not None:
        values = [getattr(obj, name) for name in names]
        return {name: v if type(v) in _SCALARS else _plain(v)
                for name, v in zip(names, values, strict=True)}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return kind(*[_plain(v) for v in obj])
    if isinstance(obj, (list, tuple)):
        return kind(_plain(v) for v in obj)
    if isinstance(obj, dict):
        return kind((_plain(k), _plain(v)) for k, v in obj.items())
    return copy.deepcopy(obj)



# ---------------------------------------------------------------- skeleton and mesh


def _add_skeleton(doc: _Document, skel: Skeleton, positions: F64) -> list[int]:
    """Joint nodes (parents first, translations relative to parents); their node indices."""
    parents = np.asarray(skel.parents, np.int64)
    nodes: list[int] = []
    for j, name in enumerate(skel.names):
        p = int(parents[j])
        offset = positions[j] - (positions[p] if p >= 0 else 0.0)
        nodes.append(doc.node(g.Node(name=name, translation=_floats(offset)),
                              nodes[p] if p >= 0 else None))
    return nodes


def inverse_bind_matrices(positions: F64) -> NDArray[np.float32]:
    """(j, 16) float32 column-major inverses of the joints' world bind matrices."""
    m = np.tile(np.eye(4), (len(positions), 1, 1))
    m[:, :3, 3] = -positions
    return np.ascontiguousarray(m.transpose(0, 2, 1).reshape(len(positions), 16), np.float32)


def float32_weights(joints: NDArray[np.int64], weights: F64) -> tuple[NDArray[np.int64],
                                                                      NDArray[np.float32]]:
    """Slots sorted by decreasing weight, weights renormalised in float32 so that each row's
    float32 sum (in slot order) is exactly 1; unused slots get joint 0."""
    w = np.clip(np.asarray(weights, np.float64), 0.0, None)
    total = geometry.row_sums(w)[:, None]
    w = np.where(total > 0.0, w / np.where(total > 0.0, total, 1.0), 0.0)
    w[total[:, 0] <= 0.0, 0] = 1.0
    j = np.asarray(joints, np.int64)
    if not bool((w[:, :-1] >= w[:, 1:]).all()):  # skinning's rows come sorted: no sort to do
        order = np.argsort(-w, axis=1, kind="stable")
        w = np.take_along_axis(w, order, axis=1)
        j = np.take_along_axis(j, order, axis=1)
    j = np.where(w > 0.0, j, 0)
    w32 = w.astype(np.float32)
    rows = np.arange(len(w32))
    # the smallest non-zero weight takes the residual
    last = geometry.row_sums((w32 > 0).astype(np.int64)) - 1
    before = _partial_sums(w32)  # sequential float32 partial sums
    prev = np.where(last > 0, before[rows, np.maximum(last - 1, 0)], np.float32(0.0))
    # 1 - prev is exact for prev >= 0.5 (Sterbenz), which holds as the slots are sorted
    w32[rows, last] = np.maximum(np.float32(1.0) - prev, np.float32(0.0))
    return j, w32


def _partial_sums(w: NDArray[np.float32]) -> NDArray[np.float32]:
    """np.cumsum(w, axis=1, dtype=np.float32) of a (n, k) float32 array, one column at a time
    (the same sequential float32 sums)."""
    out = np.empty_like(w)
    out[:, 0] = w[:, 0]
    for k in range(1, w.shape[1]):
        np.add(out[:, k - 1], w[:, k], out=out[:, k])
    return out


def _unit_normals(normals: F64, rot: F64) -> NDArray[np.float32]:
    n = np.asarray(normals, np.float64) @ rot.T
    length = _lengths(n)
    n = np.where(length > 0.0, n / np.where(length > 0.0, length, 1.0), UP)
    n32 = n.astype(np.float32)
    return np.asarray(n32 / _lengths(n32), np.float32)


def _lengths(v: NDArray[Any]) -> NDArray[Any]:
    """np.linalg.norm(v, axis=1, keepdims=True) of (n, 3) v in its own dtype (the same
    sums in the same order, without numpy's slow reduction over a 3-wide axis)."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    out: NDArray[Any] = np.sqrt(x * x + y * y + z * z)[:, None]
    return out


def _add_mesh(doc: _Document, mesh: Mesh, arrays: MeshArrays, joint_nodes: list[int],
              positions: F64) -> None:
    """The skinned mesh, its material and skin, on a scene-root node."""
    attrs = g.Attributes(
        POSITION=doc.accessor(arrays.positions, kind=g.VEC3, target=g.ARRAY_BUFFER,
                              vertex_attribute=True, bounds=True),
        NORMAL=doc.accessor(arrays.normals, kind=g.VEC3, target=g.ARRAY_BUFFER,
                            vertex_attribute=True),
    )
    if arrays.uv is not None:
        attrs.TEXCOORD_0 = doc.accessor(arrays.uv, kind=g.VEC2, target=g.ARRAY_BUFFER,
                                        vertex_attribute=True)
    attrs.JOINTS_0 = doc.accessor(arrays.joints, kind=g.VEC4, target=g.ARRAY_BUFFER,
                                  vertex_attribute=True)
    attrs.WEIGHTS_0 = doc.accessor(arrays.weights, kind=g.VEC4, target=g.ARRAY_BUFFER,
                                   vertex_attribute=True)
    indices = doc.accessor(arrays.indices, kind=g.SCALAR, target=g.ELEMENT_ARRAY_BUFFER)
    doc.gltf.materials.append(_material(mesh))
    doc.gltf.meshes.append(g.Mesh(name="body", primitives=[
        g.Primitive(attributes=attrs, indices=indices, material=0, mode=g.TRIANGLES)]))
    ibm = doc.accessor(inverse_bind_matrices(positions), kind=g.MAT4)
    doc.gltf.skins.append(g.Skin(name="skeleton", joints=list(joint_nodes),
                                 skeleton=joint_nodes[0], inverseBindMatrices=ibm))
    doc.node(g.Node(name="mesh", mesh=0, skin=0), None)


def _material(mesh: Mesh) -> g.Material:
    color = DEFAULT_BASE_COLOR if mesh.color is None else tuple(
        float(np.clip(c, 0.0, 1.0)) for c in np.asarray(mesh.color, np.float64))
    return g.Material(
        name="base" if mesh.color is not None else "default",
        pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[float(c) for c in color], metallicFactor=0.0, roughnessFactor=0.8),
        alphaMode=g.BLEND if color[3] < 1.0 else g.OPAQUE, doubleSided=False)


# ---------------------------------------------------------------- animation


def limb_joints(skel: Skeleton) -> list[int]:
    """First joints of the top-level limbs: children, with a child of their own, of the
    first joint (from the root down) that has several children; the root's child when the
    skeleton is one chain."""
    parents = np.asarray(skel.parents, np.int64)
    children = [np.flatnonzero(parents == j).tolist() for j in range(len(parents))]
    j = int(skel.root)
    while len(children[j]) == 1:
        j = children[j][0]
    kids = children[j] if children[j] else []
    if not kids:  # one chain: wave the root's child
        kids = children[int(skel.root)]
    return [c for c in kids if children[c]]


def wave_axis(bone: F64) -> F64:
    """Rotation axis for waving a bone in the image plane: the view axis made normal to it."""
    d = bone / max(float(np.linalg.norm(bone)), np.finfo(float).tiny)
    view = np.asarray(VIEW_AXIS)
    axis = view - (view @ d) * d
    if np.linalg.norm(axis) < PARALLEL_TOL:
        axis = np.cross(d, UP) if abs(float(d @ UP)) < 1.0 - PARALLEL_TOL else np.array([1.0, 0, 0])
    return np.asarray(axis / np.linalg.norm(axis), np.float64)


def _add_animation(doc: _Document, skel: Skeleton, positions: F64, joint_nodes: list[int]) -> None:
    """A looping limb wave: each limb's first joint rotates +-30 degrees, phases alternating."""
    limbs = limb_joints(skel)
    if not limbs:
        return
    parents = np.asarray(skel.parents, np.int64)
    times = np.linspace(0.0, ANIMATION_SECONDS, ANIMATION_KEYS).astype(np.float32)
    t_acc = doc.accessor(times, kind=g.SCALAR, bounds=True)
    anim = g.Animation(name="limb_wave", samplers=[], channels=[])
    for i, c in enumerate(limbs):
        child = int(np.flatnonzero(parents == c)[0])
        axis = wave_axis(positions[child] - positions[c])
        angle = WAVE_AMPLITUDE * np.sin(2.0 * np.pi * times / ANIMATION_SECONDS + np.pi * i)
        quats = np.column_stack([np.outer(np.sin(angle / 2.0), axis), np.cos(angle / 2.0)])
        quats[-1] = quats[0]  # exact loop
        q32 = quats.astype(np.float32)
        q32 /= np.linalg.norm(q32, axis=1, keepdims=True)
        out = doc.accessor(q32, kind=g.VEC4)
        anim.samplers.append(g.AnimationSampler(input=t_acc, output=out, interpolation="LINEAR"))
        anim.channels.append(g.AnimationChannel(
            sampler=len(anim.samplers) - 1,
            target=g.AnimationChannelTarget(node=joint_nodes[c], path=g.ROTATION)))
    doc.gltf.animations.append(anim)


# ---------------------------------------------------------------- ragdoll


def collider_shape(body: Body) -> tuple[dict[str, Any], F64]:
    """The KHR_implicit_shapes shape of a body and the (3, 3) rotation from shape to body."""
    s = np.maximum(np.asarray(body.size, np.float64), MIN_SHAPE_SIZE)
    if body.shape == "box":
        return {"type": "box", "box": {"size": _floats(2.0 * s[:3])}}, np.eye(3)
    if body.shape == "sphere":
        return {"type": "sphere", "sphere": {"radius": float(s[0])}}, np.eye(3)
    if body.shape == "capsule":
        return _capsule(float(s[0]), float(s[1]), 1)
    if body.shape == "ellipsoid":
        k = int(np.argmax(s))
        r = float(np.delete(s, k).max())
        return _capsule(r, float(s[k]) - r, k)
    raise ValueError(f"unknown body shape {body.shape!r}")


def _capsule(radius: float, half_height: float, axis: int) -> tuple[dict[str, Any], F64]:
    """Capsule of cap radius ``radius`` along local ``axis``; a sphere when it has no length."""
    if half_height <= MIN_SHAPE_SIZE:
        return {"type": "sphere", "sphere": {"radius": radius}}, np.eye(3)
    shape = {"type": "capsule", "capsule": {
        "height": 2.0 * half_height, "radiusTop": radius, "radiusBottom": radius}}
    # columns: where the shape's X, Y, Z go in the body frame (Y onto ``axis``)
    turn = {0: [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], 1: np.eye(3), 2: [[1, 0, 0], [0, 0, -1], [0, 1, 0]]}
    return shape, np.asarray(turn[axis], np.float64)


def constraint_frame(c: Constraint) -> F64:
    """(3, 3) world axes of a constraint: columns twist, swing axis 1, swing axis 2."""
    return np.column_stack([np.asarray(c.twist_axis, np.float64), c.swing_axis1, c.swing_axis2])


@dataclass(frozen=True, slots=True)
class _Pose:
    """A rigid transform in the glTF world: rotation matrix and translation."""

    rot: F64
    pos: F64

    def local(self, rot: F64, pos: F64) -> tuple[list[float], F64]:
        """(translation, rotation matrix) of the world pose (rot, pos) relative to this one."""
        return _floats(self.rot.T @ (pos - self.pos)), self.rot.T @ rot


@dataclass(frozen=True, slots=True)
class _Link:
    """A joint's two attachment nodes: names, bodies, poses relative to each body and the
    joint's description."""

    names: tuple[str, str]
    bodies: tuple[int, int]
    translations: tuple[list[float], list[float]]
    rotations: tuple[F64, F64]
    description: dict[str, Any]


def _add_ragdoll(doc: _Document, doll: Ragdoll, rot: F64, joint_nodes: list[int],
                 positions: F64) -> None:
    """Body, collider and joint-attachment nodes plus the document-level physics arrays."""
    world = rot @ _matrices_of_quats(np.array([b.rotation for b in doll.bodies]))
    poses = [_Pose(r, rot @ np.asarray(b.position)) for r, b in zip(world, doll.bodies, strict=True)]
    frames = [_Pose(np.eye(3), positions[b.joint]).local(p.rot, p.pos)
              for b, p in zip(doll.bodies, poses, strict=True)]
    colliders = [collider_shape(b) for b in doll.bodies]
    links = [_joint_link(doll, c, rot, poses) for c in doll.constraints]
    links += [_loop_link(doll, c, rot, poses) for c in doll.loops]
    quats = _quats_of_matrices(np.array(
        [m for _, m in frames] + [turn for _, turn in colliders]
        + [m for link in links for m in link.rotations]).reshape(-1, 3, 3))
    n = len(doll.bodies)
    body_nodes = _add_bodies(doc, doll, joint_nodes, frames, quats[:n], colliders, quats[n:2 * n])
    for k, link in enumerate(links):
        _add_link(doc, k, link, quats[2 * n + 2 * k:2 * n + 2 * k + 2], body_nodes)
    shapes = [shape for shape, _ in colliders]
    joints = [link.description for link in links]
    filters = _collision_filters(doll)
    physics: dict[str, Any] = {}
    if joints:
        physics["physicsJoints"] = joints
    if filters:
        physics["collisionFilters"] = filters
    doc.gltf.extensions = {"KHR_implicit_shapes": {"shapes": shapes},
                           **({"KHR_physics_rigid_bodies": physics} if physics else {}),
                           **_omi_document(shapes, joints, filters)}
    doc.gltf.extensionsUsed = list(PHYSICS_EXTENSIONS)


def _add_bodies(doc: _Document, doll: Ragdoll, joint_nodes: list[int],
                frames: list[tuple[list[float], F64]], quats: list[list[float]],
                colliders: list[tuple[dict[str, Any], F64]], turns: list[list[float]]) -> list[int]:
    """Each body's motion on its joint node and its frame and collider nodes under it (the
    frame's translation and quaternion relative to the joint, the collider's turn); the
    frame nodes' indices."""
    filtered = bool(doll.disabled_collisions)
    body_nodes: list[int] = []
    for i, body in enumerate(doll.bodies):
        translation, rotation = frames[i][0], quats[i]
        motion_node = doc.gltf.nodes[joint_nodes[body.joint]]
        motion = _motion(body, translation, rotation)
        motion_node.extensions = {"KHR_physics_rigid_bodies": {"motion": motion},
                                  "OMI_physics_body": {"motion": {"type": "dynamic", **motion}}}
        motion_node.extras = {"linearDamping": float(body.linear_damping),
                              "angularDamping": float(body.angular_damping)}
        node = doc.node(g.Node(name=f"body_{body.name}", translation=translation,
                               rotation=rotation), joint_nodes[body.joint])
        collider: dict[str, Any] = {"geometry": {"shape": i}}
        omi_collider: dict[str, Any] = {"shape": i}
        if filtered:
            collider["collisionFilter"] = omi_collider["collisionFilter"] = i
        doc.node(g.Node(name=f"collider_{body.name}", rotation=turns[i], extensions={
            "KHR_physics_rigid_bodies": {"collider": collider},
            "OMI_physics_body": {"collider": omi_collider}}), node)
        body_nodes.append(node)
    return body_nodes


def _omi_document(shapes: list[dict[str, Any]], joints: list[dict[str, Any]],
                  filters: list[dict[str, Any]]) -> dict[str, Any]:
    """Document-level OMI_physics_shape / _body / _joint: the KHR shapes, filters and joint
    settings, whose JSON the OMI drafts share (capsule ``height`` is the mid-height in both)."""
    out: dict[str, Any] = {"OMI_physics_shape": {"shapes": shapes}}
    if filters:
        out["OMI_physics_body"] = {"collisionFilters": filters}
    if joints:
        out["OMI_physics_joint"] = {"physicsJoints": joints}
    return out


def _motion(body: Body, centre: list[float], orientation: list[float]) -> dict[str, Any]:
    """The body's motion on its joint node: centre of mass and principal inertia axes
    (``orientation``, inertia space to node space) in the joint's frame."""
    motion: dict[str, Any] = {"centerOfMass": centre, "inertiaOrientation": orientation}
    if body.mass > 0.0 and math.isfinite(body.mass):
        motion["mass"] = float(body.mass)
    inertia = np.asarray(body.inertia, np.float64)
    if np.all(inertia > 0.0) and np.all(np.isfinite(inertia)):
        motion["inertiaDiagonal"] = _floats(inertia)
    return motion


def _joint_link(doll: Ragdoll, c: Constraint, rot: F64, poses: list[_Pose]) -> _Link:
    """A constraint's attachment nodes (parent first) and its description."""
    names = (doll.bodies[c.parent].name, doll.bodies[c.child].name)
    spans = (c.twist_span, c.swing_span1, c.swing_span2)
    description = {"limits": [{"linearAxes": [0, 1, 2], "min": 0.0, "max": 0.0}] + [
        {"angularAxes": [axis], "min": -float(s), "max": float(s)} for axis, s in enumerate(spans)]}
    return _link(rot @ constraint_frame(c), rot @ np.asarray(c.pivot, np.float64),
                 (c.parent, c.child),
                 (f"joint_{names[1]}_in_{names[0]}", f"joint_{names[1]}_in_{names[1]}"),
                 poses, description)


def _loop_link(doll: Ragdoll, c: LoopConstraint, rot: F64, poses: list[_Pose]) -> _Link:
    """A loop constraint: attachment nodes at the pivot (world-aligned) under both
    bodies, with the linear axes locked (a ball socket), and the angular ones too for a
    fixed constraint (a weld)."""
    names = (doll.bodies[c.body1].name, doll.bodies[c.body2].name)
    stem = f"{'loop' if c.kind == 'point' else 'weld'}_{names[0]}_{names[1]}_in_"
    locked = [{"linearAxes": [0, 1, 2], "min": 0.0, "max": 0.0}]
    if c.kind == "fixed":
        locked.append({"angularAxes": [0, 1, 2], "min": 0.0, "max": 0.0})
    return _link(rot, rot @ np.asarray(c.pivot, np.float64), (c.body1, c.body2),
                 (stem + names[0], stem + names[1]), poses, {"limits": locked})


def _link(frame: F64, pivot: F64, bodies: tuple[int, int], names: tuple[str, str],
          poses: list[_Pose], description: dict[str, Any]) -> _Link:
    """Attachment nodes at ``pivot`` with orientation ``frame`` under the two bodies."""
    first, second = bodies
    t1, m1 = poses[first].local(frame, pivot)
    t2, m2 = poses[second].local(frame, pivot)
    return _Link(names, bodies, (t1, t2), (m1, m2), description)


def _add_link(doc: _Document, k: int, link: _Link, quats: list[list[float]],
              body_nodes: list[int]) -> None:
    """The link's nodes (the second first); the first carries the KHR joint ``k`` pointing
    at the second (collisions between them off)."""
    first, second = link.bodies
    other = doc.node(g.Node(name=link.names[1], translation=link.translations[1],
                            rotation=quats[1]), body_nodes[second])
    joint = {"connectedNode": other, "joint": k, "enableCollision": False}
    doc.node(g.Node(name=link.names[0], translation=link.translations[0], rotation=quats[0],
                    extensions={"KHR_physics_rigid_bodies": {"joint": joint},
                                "OMI_physics_joint": dict(joint)}), body_nodes[first])


def _collision_filters(doll: Ragdoll) -> list[dict[str, Any]]:
    """One filter per body (its own system; the systems it must not touch), or [] if none."""
    if not doll.disabled_collisions:
        return []
    off: list[set[int]] = [set() for _ in doll.bodies]
    for a, b in doll.disabled_collisions:
        off[a].add(b)
        off[b].add(a)
    out = []
    for i in range(len(doll.bodies)):
        f: dict[str, Any] = {"collisionSystems": [f"body_{i}"]}
        if off[i]:
            f["notCollideWithSystems"] = [f"body_{j}" for j in sorted(off[i])]
        out.append(f)
    return out


def export_preview_glb(mesh: Mesh, skel: Skeleton, skin: SkinWeights,
                       preview: PhysicsPreview, *, arrays: MeshArrays | None = None) -> bytes:
    """preview.glb: the skinned mesh and joints of rigged.glb with the physics preview as
    the animation ``ragdoll_drop`` (a rotation and a translation channel per joint), and
    no physics extensions, so any glTF viewer plays the recorded fall as it is; ``arrays``
    as for :func:`export_glb`."""
    rot = up_rotation(np.asarray(mesh.up, np.float64))
    doc = _Document()
    positions = np.asarray(skel.positions, np.float64) @ rot.T
    joint_nodes = _add_skeleton(doc, skel, positions)
    _add_mesh(doc, mesh, arrays or mesh_arrays(mesh, skel, skin), joint_nodes, positions)
    _add_preview_animation(doc, skel, preview, rot, joint_nodes)
    return doc.to_glb()


def preview_local_poses(skel: Skeleton, preview: PhysicsPreview, rot: F64
                        ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(f, j, 3) translations and (f, j, 4) xyzw rotations of every joint node relative to
    its parent node, in the glTF frame (``rot`` takes the mesh's up onto +Y)."""
    world = Rotation.from_quat(np.asarray(preview.rotations, np.float64).reshape(-1, 4))
    turn = Rotation.from_matrix(rot)
    world = Rotation.from_quat(compose_quats(turn.as_quat(), world.as_quat()))  # turn * world
    world = Rotation.from_quat(compose_quats(world.as_quat(), turn.inv().as_quat()))  # * turn^-1
    frames, joints = preview.rotations.shape[:2]
    world_m = world.as_matrix().reshape(frames, joints, 3, 3)
    pos = np.asarray(preview.positions, np.float64) @ rot.T
    parents = np.asarray(skel.parents, np.int64)
    has = parents >= 0
    p = np.where(has, parents, 0)
    parent_m = np.where(has[None, :, None, None], world_m[:, p], np.eye(3))
    parent_p = np.where(has[None, :, None], pos[:, p], 0.0)
    local_m = np.einsum("fjki,fjkl->fjil", parent_m, world_m)  # parent^T @ child
    local_t = np.einsum("fjki,fjk->fji", parent_m, pos - parent_p)
    q = Rotation.from_matrix(local_m.reshape(-1, 3, 3)).as_quat().reshape(frames, joints, 4)
    for f in range(1, frames):  # keys of one joint in one hemisphere
        q[f, np.einsum("ji,ji->j", q[f], q[f - 1]) < 0.0] *= -1.0
    q32 = q.astype(np.float32)
    q32 /= np.linalg.norm(q32, axis=2, keepdims=True)
    return local_t.astype(np.float32), q32


def _add_preview_animation(doc: _Document, skel: Skeleton, preview: PhysicsPreview, rot: F64,
                           joint_nodes: list[int]) -> None:
    translations, rotations = preview_local_poses(skel, preview, rot)
    t_acc = doc.accessor(np.asarray(preview.times, np.float32), kind=g.SCALAR, bounds=True)
    anim = g.Animation(name="ragdoll_drop", samplers=[], channels=[])
    for j, node in enumerate(joint_nodes):
        for path, values, kind in ((g.TRANSLATION, translations[:, j], g.VEC3),
                                   (g.ROTATION, rotations[:, j], g.VEC4)):
            out = doc.accessor(np.ascontiguousarray(values), kind=kind)
            anim.samplers.append(g.AnimationSampler(input=t_acc, output=out, interpolation="LINEAR"))
            anim.channels.append(g.AnimationChannel(
                sampler=len(anim.samplers) - 1, target=g.AnimationChannelTarget(node=node, path=path)))
    doc.gltf.animations.append(anim)


def read_json(data: bytes) -> dict[str, Any]:
    """The JSON chunk of a GLB, parsed (for tests and diagnostics)."""
    return glb.read_json(data)


__all__ = ["MeshArrays", "export_glb", "export_preview_glb", "mesh_arrays", "preview_local_poses",
           "up_rotation",
           "inverse_bind_matrices", "float32_weights",
           "limb_joints", "wave_axis", "collider_shape", "constraint_frame", "read_json"]
