"""The one typed options model, shared by the CLI, the API and the worker."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

UpAxis = Literal["auto", "+x", "-x", "+y", "-y", "+z", "-z"]
SUPPORTED_FORMATS: tuple[str, ...] = ("obj", "stl", "ply", "off", "glb", "gltf")


# Bounds that keep every number meaningful (and every product of them finite).
MAX_MESH_VERTICES = 50_000_000
MAX_MESH_FACES = 100_000_000
MAX_WORK_VERTICES = 2_000_000  # the proxy's face corners key into one int64
MIN_WORK_VERTICES = 1_000
MIN_DENSITY, MAX_DENSITY = 0.01, 1.0e5  # kg/m^3: thinner than air .. 4x osmium
MIN_TOTAL_MASS, MAX_TOTAL_MASS = 1.0e-6, 1.0e7  # kg: a milligram .. ten kilotonnes
MIN_UNIT_SCALE = 1.0e-6  # metres per input unit: a micrometre
MAX_SEED = 2**63 - 1


class PipelineOptions(BaseModel):
    """Every knob of one pipeline run. Defaults work for any mesh. Every number is finite
    and in range (NaN and infinities are refused)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    up_axis: UpAxis = Field("+y", description="Up axis of the input; 'auto' detects it.")
    unit_scale: float = Field(
        1.0, ge=MIN_UNIT_SCALE, le=1000.0,
        description="Metres per input unit (0.01 for centimetres, 0.0254 for inches); every "
        "output is in metres, so masses and physics follow the real size.",
    )
    max_vertices: int = Field(
        1_000_000, ge=3, le=MAX_MESH_VERTICES,
        description="Refuse meshes with more vertices (the service's own limit is a ceiling).",
    )
    max_faces: int = Field(
        2_000_000, ge=1, le=MAX_MESH_FACES,
        description="Refuse meshes with more faces (the service's own limit is a ceiling).",
    )
    work_vertices: int = Field(
        250_000, ge=0, le=MAX_WORK_VERTICES,
        description="Meshes with more vertices are rigged on a simplified proxy with at most "
        "this many (vertex clustering within each connected body); every vertex of the "
        "original, which the GLB keeps, gets its cell's skin weights. 0 rigs every mesh as "
        "it is; below 1000 is refused.",
    )
    min_component_share: float = Field(
        0.02, ge=0.0, le=1.0,
        description="Disconnected bodies below this share of the largest one's area are "
        "kept in the output but not rigged (eyes, teeth, small props).",
    )
    view_search: bool = Field(True, description="Refine the PCA view by a direction search.")
    silhouette: Literal["contour", "alpha"] = Field(
        "contour", description="Exact front/back contour outline, or the report's optimal alpha shape."
    )
    outline_points: int = Field(
        200, ge=32, le=2000, description="Outline resampling count before the CDT."
    )
    prune_min_edges: int = Field(3, ge=0, description="Drop leaf axes shorter than this many edges.")
    lifting: Literal["raycast", "second_projection"] = Field(
        "raycast", description="How axis points get their depth."
    )
    bend_angle_deg: float = Field(
        18.0, gt=0.0, lt=180.0, description="Insert a middle joint where the axis bends more."
    )
    root: Literal["pelvis", "central"] = Field(
        "pelvis", description="Root choice: humanoid pelvis when found, else the most central joint."
    )
    end_joints: bool = Field(
        False,
        description="Also write a joint at the far end of every chain (a tip such as "
        "'hand_end' or Mixamo's 'HeadTop_End', which drives no vertex). Off, as in most glTF "
        "rigs: each chain ends at its last bone's joint; the tips still shape the skin "
        "weights and the bodies.",
    )
    bone_names: Literal["standard", "vrm", "mixamo", "unreal"] = Field(
        "standard",
        description="Joint naming in skeleton.json, the GLB, ragdoll.json and MJCF: our own "
        "('pelvis', 'thigh_l'), VRM 1.0 humanBones ('hips', 'leftUpperLeg'), Mixamo "
        "('mixamorig:Hips', 'mixamorig:LeftUpLeg') or Unreal ('pelvis', 'thigh_l', 'spine_01'). "
        "Joints with no standard role keep their own names.",
    )
    shape: Literal["ellipsoid", "capsule", "box"] = Field(
        "capsule", description="Ragdoll body shape."
    )
    density: float | None = Field(
        None, ge=MIN_DENSITY, le=MAX_DENSITY,
        description="Body density in kg/m^3; overrides total_mass when set.",
    )
    total_mass: float | None = Field(
        None, ge=MIN_TOTAL_MASS, le=MAX_TOTAL_MASS,
        description="Total ragdoll mass in kg; default scales 70 kg by volume.",
    )
    max_influences: int = Field(4, ge=1, le=4, description="Skin influences per vertex.")
    test_animation: bool = Field(True, description="Add a short limb-wave animation to the GLB.")
    physics_preview: bool = Field(
        True, description="Simulate the ragdoll falling onto a floor (MuJoCo, 3 s at 30 fps) "
        "and return it as the animation of preview.glb.",
    )
    debug_images: bool = Field(
        False, description="Also return the stage pictures as PNG artifacts debug_<picture>.png "
        "(silhouette, triangulation, chordal_axis, skeleton, decomposition, joint_segments, bodies).",
    )
    seed: int = Field(0, ge=0, le=MAX_SEED, description="Seed for every random choice.")

    @field_validator("work_vertices")
    @classmethod
    def _work_size(cls, value: int) -> int:
        if 0 < value < MIN_WORK_VERTICES:
            raise ValueError(f"work_vertices must be 0 (no proxy) or at least {MIN_WORK_VERTICES}")
        return value
