"""The single orchestrator: runs every stage in order, times each, collects diagnostics."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from autoragdoll.pipeline import (
    chordal_axis,
    decomposition,
    end_joints,
    mesh_io,
    preview,
    projection,
    proxy,
    ragdoll,
    refinement,
    render,
    silhouette,
    skeleton,
    skinning,
    triangulation,
)
from autoragdoll.pipeline.export import documents, gltf, mjcf, ragdoll_json
from autoragdoll.pipeline.geometry import RigSurface
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import (
    ChordalAxis,
    CurveSkeleton,
    Decomposition,
    Mesh,
    PipelineResult,
    Projection,
    Silhouette,
    Skeleton,
    Triangulation,
)
from autoragdoll.pipeline.timing import ProgressHook, StageTimer

# Stage names, in run order, and the row of the 2014 report's Table 1 each maps onto.
STAGES: dict[str, str] = {
    "mesh_loading": "(not in Table 1)",
    "proxy": "(not in Table 1)",
    "projection": "3D silhouette detection",
    "silhouette": "3D silhouette detection",
    "triangulation": "Triangulation creation",
    "chordal_axis": "Curve skeleton extraction",
    "refinement": "Curve skeleton refinement",
    "decomposition": "Decomposition creation",
    "skeleton": "Animation skeleton creation",
    "skinning": "(not in Table 1)",
    "ragdoll": "Ragdoll creation",
    "transfer": "(not in Table 1)",
    "physics_preview": "(not in Table 1)",
    "export": "(not in Table 1)",
    "debug_images": "(not in Table 1)",
}
OPTIONAL_STAGES = ("physics_preview", "debug_images")
PROXY_STAGES = ("proxy", "transfer")  # only for meshes above work_vertices

log = logging.getLogger("autoragdoll.pipeline")


@dataclass(frozen=True, slots=True)
class MeshSource:
    """Raw upload bytes plus their declared format (one of SUPPORTED_FORMATS)."""

    data: bytes
    file_type: str


def run_pipeline(
    source: Mesh | MeshSource,
    options: PipelineOptions | None = None,
    *,
    progress: ProgressHook | None = None,
) -> PipelineResult:
    """Run the whole pipeline on a mesh (or raw bytes) and return every result.

    ``progress(stage, index, total)`` is called before each stage, and
    ``progress(stage, index, total, fraction)`` from within long stages (skinning,
    physics_preview) with the finished share of the stage; raising
    :class:`autoragdoll.pipeline.errors.Canceled` from it stops the run at that check.
    """
    opts = options or PipelineOptions()
    skipped = sum(1 for name in OPTIONAL_STAGES if not getattr(opts, name))
    timer = StageTimer(progress, total=len(STAGES) - skipped - len(PROXY_STAGES))
    with timer.stage("mesh_loading"):
        original = mesh_io.to_metres(
            source
            if isinstance(source, Mesh)
            else mesh_io.load_mesh(source.data, file_type=source.file_type, options=opts),
            opts.unit_scale,
        )
    px = None
    if proxy.needed(original, opts.work_vertices):
        timer.expect(timer.total_stages + len(PROXY_STAGES))
        with timer.stage("proxy"):
            px = proxy.build(original, opts.work_vertices)
    mesh = original if px is None else px.mesh  # what every stage up to the ragdoll rigs
    with timer.stage("projection"):
        proj = projection.run(mesh, options=opts)
    sil, tri, axis, (front, side) = _look(mesh, proj, opts, timer, second_looks=True)
    if axis.diagnostics["humanoid"]:
        side = None
    if front is not None:  # a standing figure not seen as a biped: look from its front too
        sil2, tri2, axis2, _ = _look(mesh, front, opts, timer)
        if axis2.diagnostics["humanoid"]:
            proj, sil, tri, axis, side = front, sil2, tri2, axis2, None
    if side is not None:  # a long body seen nearly from its side: look from exactly its side
        sil, tri, axis, _ = _look(mesh, side, opts, timer)
        proj = side
    with timer.stage("refinement"):
        surface = RigSurface.build(mesh)  # one ray index (BVH) for every ray-casting stage
    sil, tri, axis, (curve, decomp, skel) = _built_look(mesh, proj, (sil, tri, axis), opts,
                                                        timer, surface)
    if skel.classification != "biped":
        # no biped: look again along the thinnest horizontal direction (a standing walker's
        # front, a four-legged animal's exact side); see _better_look for which is kept
        thin = projection.thin_view(mesh, proj, options=opts)
        if thin is not None:
            sil2, tri2, axis2, again = _built_look(mesh, thin, _look(mesh, thin, opts, timer)[:3],
                                                   opts, timer, surface)
            if _better_look(again[2], skel):
                proj, sil, tri, axis = thin, sil2, tri2, axis2
                curve, decomp, skel = again
    with timer.stage("skinning") as report:
        skin = skinning.run(mesh, skel, options=opts, surface=surface, progress=report)
    with timer.stage("ragdoll"):
        doll = ragdoll.run(mesh, skel, options=opts)
        if not opts.end_joints:  # chain tips have shaped weights and bodies; drop them now
            skel, skin, doll = end_joints.drop(skel, skin, doll, surface)
    work_skel, work_skin = skel, skin  # the proxy's, for the pictures
    if px is not None:
        with timer.stage("transfer"):
            skel, skin = proxy.transfer(px, skel, skin)
    motion, xml = None, None
    if opts.physics_preview and doll.bodies:
        with timer.stage("physics_preview") as report:
            xml = mjcf.to_mjcf(doll, skel)  # the model simulated, then ragdoll.xml
            motion = preview.run(original, skel, doll, progress=report, model_xml=xml)
    with timer.stage("export"):
        arrays = gltf.mesh_arrays(original, skel, skin)  # rigged.glb's and preview.glb's mesh
        artifacts = {
            "skeleton.json": documents.skeleton_json(skel),
            "ragdoll.json": ragdoll_json.to_json(doll, skel),
            "ragdoll.xml": mjcf.to_mjcf(doll, skel) if xml is None else xml,
            "rigged.glb": gltf.export_glb(original, skel, skin, doll, options=opts,
                                          arrays=arrays),
        }
        if motion is not None:
            artifacts["preview.glb"] = gltf.export_preview_glb(original, skel, skin, motion,
                                                               arrays=arrays)
    diagnostics = _diagnostics(original, proj, tri, axis, curve, skel, doll)
    if px is not None:
        diagnostics["proxy"] = proxy.diagnostics(px, original)
    if motion is not None:
        diagnostics["physics_preview"] = motion.diagnostics
    if opts.debug_images:
        with timer.stage("debug_images"):
            artifacts.update(render.debug_pngs(PipelineResult(
                mesh=mesh, projection=proj, silhouette=sil, triangulation=tri, axis=axis,
                curve=curve, decomposition=decomp, skeleton=work_skel, skin=work_skin,
                ragdoll=doll, artifacts={}, timings={}, diagnostics=diagnostics)))
    timings = {"stages": dict(timer.stages), "total": timer.total}
    log.info("pipeline done in %.3f s: %d joints, %d bodies", timer.total, len(skel.names),
             len(doll.bodies), extra={"stage": "pipeline", "duration_s": round(timer.total, 6)})
    artifacts["timings.json"] = documents.dumps(
        {**timings, "report_table1": {k: STAGES[k] for k in timer.stages}}
    )
    artifacts["diagnostics.json"] = documents.dumps(diagnostics)
    return PipelineResult(
        mesh=original, projection=proj, silhouette=sil, triangulation=tri, axis=axis,
        curve=curve, decomposition=decomp, skeleton=skel, skin=skin, ragdoll=doll,
        artifacts=artifacts, timings=timings, diagnostics=diagnostics,
        physics_preview=motion, working_mesh=None if px is None else px.mesh,
    )


def _better_look(again: Skeleton, first: Skeleton) -> bool:
    """Whether the second look's skeleton is kept over the first's (no biped): it fits a
    template the first did not (a biped, or a quadruped where the first fit none), or
    stands on more separate ground contacts (feet the first look saw one behind the
    other), or both are quadrupeds (an animal is rigged from its exact side)."""
    if again.classification != first.classification and first.classification == "other":
        return True
    if again.classification == "biped":
        return True
    if again.classification == first.classification == "quadruped":
        return True
    return again.classification == first.classification and _feet(again) > _feet(first)


def _feet(skel: Skeleton) -> int:
    """Separate ground contacts the skeleton's classification counted."""
    return int(skel.diagnostics["classification"]["ground_contacts"])


def _built_look(mesh: Mesh, proj: Projection,
                look: tuple[Silhouette, Triangulation, ChordalAxis], opts: PipelineOptions,
                timer: StageTimer, surface: RigSurface
                ) -> tuple[Silhouette, Triangulation, ChordalAxis,
                           tuple[CurveSkeleton, Decomposition, Skeleton]]:
    """One look's outline, triangulation and axis, and what they are built into. A torso
    the biped template could not dress (a fish's forked tail taken for a pelvis and legs)
    leaves a shape that is no biped: its axis is pruned again with no torso, and built."""
    sil, tri, axis = look
    built = _lift_and_build(mesh, proj, axis, opts, timer, surface)
    if built[2].classification == "other" and axis.diagnostics["humanoid"]:
        sil, tri, axis, _ = _look(mesh, proj, opts, timer, find_torso=False)
        built = _lift_and_build(mesh, proj, axis, opts, timer, surface)
    return sil, tri, axis, built


def _lift_and_build(mesh: Mesh, proj: Projection, axis: ChordalAxis, opts: PipelineOptions,
                    timer: StageTimer, surface: RigSurface
                    ) -> tuple[CurveSkeleton, Decomposition, Skeleton]:
    """Lifted curve skeleton, decomposition and animation skeleton of one look, timed."""
    if opts.lifting == "raycast":
        with timer.stage("refinement"):
            curve = refinement.raycast(mesh, proj, axis, surface)
    else:
        with timer.stage("refinement"):
            rough = refinement.slab_lift(mesh, proj, axis)
        with timer.stage("decomposition"):
            rough_parts = decomposition.run(mesh, rough)
        with timer.stage("refinement"):
            curve = refinement.second_projection(mesh, proj, rough, rough_parts)
    with timer.stage("decomposition"):
        decomp = decomposition.run(mesh, curve)
    with timer.stage("skeleton"):
        skel = skeleton.run(mesh, axis, curve, decomp, options=opts, surface=surface)
    return curve, decomp, skel


def _look(mesh: Mesh, view: Projection, opts: PipelineOptions, timer: StageTimer, *,
          second_looks: bool = False, find_torso: bool = True
          ) -> tuple[Silhouette, Triangulation, ChordalAxis,
                     tuple[Projection | None, Projection | None]]:
    """Outline, triangulation and chordal axis along ``view``; with ``second_looks``, and
    when the axis is not a biped's, or a biped's found only on weak cues (a wide head's
    corner for its head, a notch between touching legs for its crotch: a view from three
    quarters can see a figure so), the front and side views worth a second look (or None),
    timed with the axis."""
    with timer.stage("silhouette"):
        sil = silhouette.run(mesh, view, options=opts)
    with timer.stage("triangulation"):
        tri = triangulation.run(sil, options=opts)
    with timer.stage("chordal_axis"):
        axis = chordal_axis.run(
            tri, sil, up_alignment=float(abs(mesh.up @ view.basis[1])), options=opts,
            find_torso=find_torso)
        again: tuple[Projection | None, Projection | None] = (None, None)
        if second_looks and not axis.diagnostics["humanoid_firm"]:
            again = (projection.front_view(mesh, view, options=opts),
                     projection.side_view(mesh, view, options=opts))
    return sil, tri, axis, again


def _diagnostics(mesh: Any, proj: Any, tri: Any, axis: Any, curve: Any, skel: Any,
                 doll: Any) -> dict[str, Any]:
    """Numbers a person reads to judge a run: view, triangle classes, pruning, containment."""
    import numpy as np

    from autoragdoll.pipeline.results import TRIANGLE_CLASS_NAMES

    counts = np.bincount(tri.kinds, minlength=len(TRIANGLE_CLASS_NAMES))
    return {
        "vertices": int(len(mesh.vertices)),
        "faces": int(len(mesh.faces)),
        "watertight": bool(mesh.watertight),
        "view_direction": [float(x) for x in proj.basis[2]],
        "projected_area": float(proj.area),
        "pca_projected_area": float(proj.pca_area),
        "triangles": {n: int(c) for n, c in zip(TRIANGLE_CLASS_NAMES, counts, strict=True)},
        "branches_before_pruning": int(axis.branches_before_pruning),
        "branches_after_pruning": int(len(axis.branches)),
        "branches_lifted": int(len(curve.branches)),
        "axis": axis.diagnostics,
        "lifting": curve.diagnostics,
        "skeleton": skel.diagnostics,
        "ragdoll": doll.diagnostics,
        "joints": int(len(skel.names)),
    }
