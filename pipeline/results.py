"""Typed, immutable stage results: frozen dataclasses of read-only numpy arrays.

Every stage is a pure function from some of these to a new one. Shapes are given as
``(n, 3) float64`` and so on; ``n`` is the vertex count of :class:`Mesh` throughout.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
BoolA = NDArray[np.bool_]

# Triangle classes of the constrained Delaunay triangulation (by count of outline edges).
JUNCTION, SLEEVE, TERMINAL, ISOLATED = 0, 1, 2, 3
TRIANGLE_CLASS_NAMES = ("junction", "sleeve", "terminal", "isolated")

# Rigid body shape kinds (see Body.size) and loop-constraint kinds (see LoopConstraint).
ShapeKind = Literal["ellipsoid", "capsule", "box", "sphere"]
SHAPE_KINDS: tuple[ShapeKind, ...] = ("ellipsoid", "capsule", "box", "sphere")
LoopKind = Literal["point", "fixed"]
# A long stage's progress report: called with the finished share of the stage (0..1); it
# may raise (errors.Canceled) to stop the run at that check.
Progress = Callable[[float], None]


def frozen_array(a: Any, dtype: Any = None) -> Any:
    """Return a C-contiguous read-only copy of ``a``."""
    out = np.array(a, dtype=dtype, copy=True, order="C")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, slots=True)
class Mesh:
    """A loaded mesh merged into one world frame.

    vertices : (n, 3) float64, world space of the input file
    faces : (m, 3) int64
    normals : (n, 3) float64 vertex normals
    uv : (n, 2) float64 or None, texture coordinates when the input has them
    color : (4,) float64 RGBA base colour in [0, 1], or None
    component : (n,) int64 connected-body label of each vertex
    rig_mask : (n,) bool, vertices of the bodies chosen for rigging (by size)
    up : (3,) float64 unit up vector in the input frame
    """

    vertices: F64
    faces: I64
    normals: F64
    uv: F64 | None
    color: F64 | None
    component: I64
    rig_mask: BoolA
    up: F64
    source_format: str = ""
    watertight: bool = False


@dataclass(frozen=True, slots=True)
class Projection:
    """The view with the largest projected area.

    basis : (3, 3) float64, rows (u, v, d); u, v span the image plane, d is the view
        direction, right-handed (u x v = d). ``v`` is the up axis projected on the plane.
    points : (n, 2) float64, every vertex in image coordinates (x = v.u, y = v.v)
    depth : (n,) float64, every vertex's coordinate along d
    area : float, projected area of the chosen view
    pca_area : float, projected area of the PCA first guess
    """

    basis: F64
    points: F64
    depth: F64
    area: float
    pca_area: float
    candidates_tried: int = 0


@dataclass(frozen=True, slots=True)
class Silhouette:
    """Outline of the projected mesh in image coordinates.

    rings : tuple of (k_i, 2) float64 closed rings (first point not repeated); ring 0 of
        each polygon is its exterior, the rest its holes; see ``ring_polygon``
    ring_polygon : (r,) int64, polygon index of each ring
    ring_is_hole : (r,) bool
    area : float
    method : "contour" or "alpha"
    alpha : float, the alpha used (0.0 for contour)
    geometry : the shapely (Multi)Polygon, for rendering and point-in-outline tests
    ring_vertex : tuple of (k_i,) int64, the mesh vertex each ring point comes from (or
        its nearest projected vertex): the 2D <-> 3D correspondence of the 3D silhouette
    """

    rings: tuple[F64, ...]
    ring_polygon: I64
    ring_is_hole: BoolA
    area: float
    method: str
    alpha: float
    geometry: Any = field(repr=False)
    ring_vertex: tuple[I64, ...] = ()


@dataclass(frozen=True, slots=True)
class Triangulation:
    """Constrained Delaunay triangulation of the resampled outline.

    points : (p, 2) float64, outline samples
    triangles : (t, 3) int64, indices into points, counter-clockwise
    neighbors : (t, 3) int64, triangle across edge i (edge i joins corners i and i+1), -1 at
        the outline
    kinds : (t,) int64, JUNCTION / SLEEVE / TERMINAL / ISOLATED
    spacing : float, arc-length step of the resampled outline
    point_vertex : (p,) int64, nearest silhouette mesh vertex of each sample (2D <-> 3D)
    """

    points: F64
    triangles: I64
    neighbors: I64
    kinds: I64
    spacing: float
    point_vertex: I64


@dataclass(frozen=True, slots=True)
class ChordalAxis:
    """Pruned, acyclic chordal axis as a graph of branches in image coordinates.

    nodes : (q, 2) float64, branch end points (leaves and junctions)
    node_degree : (q,) int64
    branches : tuple of (k_i, 2) float64 polylines, smoothed and resampled, running from
        node ``branch_nodes[i, 0]`` to node ``branch_nodes[i, 1]``
    branch_nodes : (b, 2) int64
    branch_radius : tuple of (k_i,) float64, distance of each point to the outline (l_kj)
    spine : (b,) bool, branches that the shape reasoning made into the spine
    branches_before_pruning : int
    diagnostics : free-form numbers for diagnostics.json
    node_role : (q,) role names found by the shape reasoning ("pelvis", "chest", "neck",
        "head", "foot_l", "foot_r"), "" elsewhere
    loops : node index pairs where a cycle of the axis was cut: both are leaves at the same
        point, the two ends of the cut loop
    """

    nodes: F64
    node_degree: I64
    branches: tuple[F64, ...]
    branch_nodes: I64
    branch_radius: tuple[F64, ...]
    spine: BoolA
    branches_before_pruning: int
    diagnostics: dict[str, Any] = field(default_factory=dict)
    node_role: tuple[str, ...] = ()
    loops: tuple[tuple[int, int], ...] = ()


@dataclass(frozen=True, slots=True)
class CurveSkeleton:
    """The chordal axis lifted into 3D, in the mesh's world frame.

    nodes : (q, 3) float64
    branches : tuple of (k_i, 3) float64 polylines, matching ChordalAxis.branches except
        that a branch found to cover two overlapping limbs is split into two
    branch_nodes : (b, 2) int64
    branch_radius : tuple of (k_i,) float64, local body radius at each point
    method : "raycast" or "second_projection"
    node_copies : (new node, axis node) pairs: the leaf node a split branch's copy ends at,
        and the ChordalAxis leaf it copies (node indices below ``len(axis.nodes)`` are the
        axis's own)
    """

    nodes: F64
    branches: tuple[F64, ...]
    branch_nodes: I64
    branch_radius: tuple[F64, ...]
    method: str
    diagnostics: dict[str, Any] = field(default_factory=dict)
    node_copies: tuple[tuple[int, int], ...] = ()


@dataclass(frozen=True, slots=True)
class Decomposition:
    """Assignment of every mesh vertex to a curve-skeleton branch.

    vertex_branch : (n,) int64, branch index; -1 for vertices outside ``rig_mask``
    score : (n,) float64, the report's s(v, k) of the chosen branch
    """

    vertex_branch: I64
    score: F64


@dataclass(frozen=True, slots=True)
class Skeleton:
    """Animation skeleton: a tree of named joints in the mesh's world frame.

    names : tuple of j unique, readable joint names
    parents : (j,) int64, parent index, -1 for the root only; parents precede children
    positions : (j, 3) float64, world positions
    root : int, index of the root joint (always 0)
    vertex_joint : (n,) int64, the joint whose bone drives each vertex (the proximal
        joint of the bone segment it lies on); a joint with a child, or a chain's last
        joint once its tip is dropped (see ``end_joints``)
    up : (3,) float64
    loops : joint index pairs closing a cut loop of the axis (the cut's two ends)
    classification : "biped", "quadruped" or "other"
    forward : (3,) float64 unit vector the character faces, or None when it has no front
    humanoid : VRM 1.0 humanBone -> joint name (bipeds: every required bone)
    quadruped : quadruped role -> joint name (quadrupeds)
    """

    names: tuple[str, ...]
    parents: I64
    positions: F64
    root: int
    vertex_joint: I64
    up: F64
    diagnostics: dict[str, Any] = field(default_factory=dict)
    loops: tuple[tuple[int, int], ...] = ()
    classification: str = "other"
    forward: F64 | None = None
    humanoid: dict[str, str] = field(default_factory=dict)
    quadruped: dict[str, str] = field(default_factory=dict)

    @property
    def bones(self) -> I64:
        """(j-1, 2) int64 (parent, child) pairs."""
        child = np.flatnonzero(self.parents >= 0)
        return np.stack([self.parents[child], child], axis=1).astype(np.int64)


@dataclass(frozen=True, slots=True)
class SkinWeights:
    """Per-vertex skin weights.

    joints : (n, 4) int64 joint indices (unused slots 0 with weight 0)
    weights : (n, 4) float64, non-negative, rows sum to 1
    """

    joints: I64
    weights: F64


@dataclass(frozen=True, slots=True)
class ContactFriction:
    """Friction of contacts: Coulomb ``sliding`` coefficient; ``torsional`` and ``rolling``
    are lengths (m), the lever arm at which the normal force resists spinning and rolling
    (MuJoCo's condim 6 coefficients, Bullet's spinning and rolling friction)."""

    sliding: float
    torsional: float
    rolling: float


@dataclass(frozen=True, slots=True)
class Body:
    """One rigid body in bind pose, world frame.

    shape : "ellipsoid" | "capsule" | "box" | "sphere"
    size : ellipsoid radii (3,), capsule (radius, half_height) along local Y, box
        half_extents (3,), sphere (radius,)
    position : (3,) float64, centre of mass
    rotation : (4,) float64 quaternion [x, y, z, w], local -> world
    mass : kg
    inertia : (3,) float64 principal moments in the local frame (kg m^2)
    linear_damping, angular_damping : fraction of velocity removed per second (Bullet's
        setDamping convention, v *= (1 - d) ** dt); the rate form is -ln(1 - d) (1/s)
    friction : the body's contact friction (engines combining two bodies take the larger)
    """

    name: str
    joint: int
    shape: ShapeKind
    size: F64
    position: F64
    rotation: F64
    mass: float
    inertia: F64
    linear_damping: float
    angular_damping: float
    friction: ContactFriction

    @property
    def axes(self) -> F64:
        """(3, 3) rotation matrix (columns: local X, Y, Z in world)."""
        return np.asarray(Rotation.from_quat(self.rotation).as_matrix(), np.float64)


@dataclass(frozen=True, slots=True)
class Constraint:
    """Cone-twist constraint between two bodies (indices into Ragdoll.bodies).

    pivot : (3,) float64 world point
    twist_axis : (3,) float64 unit world axis (along the child's bone)
    swing_axis1 : (3,) float64 unit, the child body's local X made normal to the twist
        axis (its local Z, then Y, when X is nearly parallel to it)
    swing_axis2 : (3,) float64 unit, twist_axis x swing_axis1
    swing_span1, swing_span2, twist_span : half ranges (radians) of the rotation about
        swing_axis1, swing_axis2 and twist_axis
    friction_torque : Coulomb friction torque (N m) about each of its axes
    """

    parent: int
    child: int
    pivot: F64
    twist_axis: F64
    swing_axis1: F64
    swing_axis2: F64
    swing_span1: float
    swing_span2: float
    twist_span: float
    friction_torque: float


@dataclass(frozen=True, slots=True)
class LoopConstraint:
    """A constraint beside the joint tree, joining two bodies at a world pivot.

    kind : "point", a ball socket without limits (closes a skeleton loop such as a cup
        handle), or "fixed", a weld holding the bodies' bind-pose relative pose (two parts
        of one rigid piece, such as a cup wall's front and back, fused in the mesh)
    """

    body1: int
    body2: int
    pivot: F64
    kind: LoopKind = "point"


@dataclass(frozen=True, slots=True)
class Ragdoll:
    """Rigid bodies, joints, the pairs whose collisions are off, and the world they live in.

    up : (3,) float64 unit up vector
    gravity : float, acceleration (m/s^2) along -up
    vertical_span : (lowest, highest) body point along up at bind pose (m)
    friction : model-wide contact friction (the floor's; each body's own is at least this)
    loops : point and fixed constraints beside the tree of ``constraints`` (see LoopConstraint)
    """

    bodies: tuple[Body, ...]
    constraints: tuple[Constraint, ...]
    disabled_collisions: tuple[tuple[int, int], ...]
    root: int
    up: F64
    gravity: float
    vertical_span: tuple[float, float]
    friction: ContactFriction
    diagnostics: dict[str, Any] = field(default_factory=dict)
    loops: tuple[LoopConstraint, ...] = ()


@dataclass(frozen=True, slots=True)
class PhysicsPreview:
    """The ragdoll's drop simulated in MuJoCo, sampled at a fixed frame rate.

    times : (f,) seconds from 0
    rotations : (f, j, 4) each skin joint's world rotation from its bind pose, xyzw, in the
        mesh's world frame; consecutive keys of a joint in one hemisphere
    positions : (f, j, 3) each skin joint's world position
    diagnostics : simulated seconds, steps, time step, finite state, end speed, warnings
    """

    times: F64
    rotations: F64
    positions: F64
    diagnostics: dict[str, Any]


@dataclass(frozen=True, slots=True)
class PipelineResult:
    """Everything one run made. ``artifacts`` maps file names to their exact bytes.

    ``mesh``, ``skeleton.vertex_joint`` and ``skin`` are the input's vertices; a large input
    rigged on a proxy has ``working_mesh``, the proxy that the projection through the ragdoll
    saw (``decomposition`` and the pictures are the proxy's), else None.
    """

    mesh: Mesh
    projection: Projection
    silhouette: Silhouette
    triangulation: Triangulation
    axis: ChordalAxis
    curve: CurveSkeleton
    decomposition: Decomposition
    skeleton: Skeleton
    skin: SkinWeights
    ragdoll: Ragdoll
    artifacts: dict[str, bytes]
    timings: dict[str, Any]
    diagnostics: dict[str, Any]
    physics_preview: PhysicsPreview | None = None
    working_mesh: Mesh | None = None
