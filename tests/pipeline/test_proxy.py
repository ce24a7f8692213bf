"""Large meshes: rigged on a clustered proxy, every original vertex skinned (geometry only)."""

from __future__ import annotations

import functools
import io
from pathlib import Path

import numpy as np
import pydantic
import pygltflib
import pytest
import trimesh

from autoragdoll.pipeline import proxy, samples
from autoragdoll.pipeline.biped_template import REQUIRED
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import PipelineResult
from tests.pipeline.test_gltf_export import assert_clean, validate

WORK = 3_000  # the T-posed sample has 4,200 vertices


@functools.cache
def _glb() -> bytes:
    return bytes(samples.make("humanoid").mesh.export(file_type="glb"))


@functools.cache
def _run(work_vertices: int) -> PipelineResult:
    return run_pipeline(MeshSource(_glb(), "glb"),
                        PipelineOptions(work_vertices=work_vertices, physics_preview=False))


def _dense(res: PipelineResult) -> np.ndarray:
    n, j = len(res.skin.joints), len(res.skeleton.names)
    out = np.zeros((n, j))
    np.add.at(out, (np.repeat(np.arange(n), 4), res.skin.joints.ravel()), res.skin.weights.ravel())
    return out


def test_the_proxy_has_at_most_the_asked_vertices_and_clean_faces() -> None:
    res = _run(0)
    px = proxy.build(res.mesh, WORK)
    assert (1.0 - proxy.TARGET_SLACK) * WORK * 0.8 <= len(px.mesh.vertices) <= WORK
    f = px.mesh.faces
    assert ((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])).all()
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    assert len(px.cell) == len(res.mesh.vertices) and px.cell.max() == len(px.mesh.vertices) - 1
    # each proxy vertex is its cell's centre: within a cell's diagonal of every member
    gap = np.linalg.norm(res.mesh.vertices - px.mesh.vertices[px.cell], axis=1)
    assert gap.max() <= np.sqrt(3.0) * px.size + 1e-12


def test_bodies_closer_than_a_cell_stay_apart() -> None:
    """Two spheres 1 mm apart, cells several mm wide: no cell holds both, so the proxy has
    two bodies, each with its own vertices."""
    a = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    b = a.copy()
    b.apply_translation([0.201, 0.0, 0.0])
    glb = trimesh.util.concatenate([a, b]).export(file_type="glb")
    from autoragdoll.pipeline import mesh_io

    mesh = mesh_io.load_mesh(glb, file_type="glb", options=PipelineOptions())
    px = proxy.build(mesh, 1_000)
    assert px.size > 0.001
    assert len(np.unique(px.mesh.component)) == 2
    for body in np.unique(mesh.component):
        assert set(np.unique(px.mesh.component[px.cell[mesh.component == body]])) == {body}


def test_a_mesh_above_work_vertices_is_rigged_on_a_proxy_and_every_vertex_skinned(
        tmp_path: Path) -> None:
    direct, via = _run(0), _run(WORK)
    assert "proxy" not in direct.diagnostics
    d = via.diagnostics["proxy"]
    assert d["vertices"] <= WORK < d["original_vertices"] == len(direct.mesh.vertices)
    assert list(via.timings["stages"])[:2] == ["mesh_loading", "proxy"]
    assert "transfer" in via.timings["stages"] and "transfer" not in direct.timings["stages"]
    assert via.working_mesh is not None and len(via.working_mesh.vertices) == d["vertices"]
    # the outputs are the original's: every vertex, each with weights summing to one
    assert len(via.mesh.vertices) == len(via.skin.weights) == len(via.skeleton.vertex_joint)
    assert np.allclose(via.skin.weights.sum(axis=1), 1.0)
    skel = via.skeleton
    assert skel.classification == "biped" and set(REQUIRED) <= set(skel.humanoid)
    assert skel.diagnostics["joints_inside"] == 1.0
    assert len(skel.names) == len(direct.skeleton.names)
    # the joints sit at the figure's anatomy as the direct run's do (within 10 cm, 5 cm on
    # average, on a 1.75 m figure), and the vertices' strongest joint is the direct run's
    # almost everywhere
    truth = samples.make("humanoid").joints
    pairs = {"leftUpperArm": "shoulder_l", "leftLowerArm": "elbow_l", "leftHand": "wrist_l",
             "rightLowerArm": "elbow_r", "rightHand": "wrist_r", "leftUpperLeg": "hip_l",
             "leftLowerLeg": "knee_l", "leftFoot": "ankle_l", "rightLowerLeg": "knee_r",
             "rightFoot": "ankle_r", "neck": "neck"}
    errs = [float(np.linalg.norm(skel.positions[skel.names.index(skel.humanoid[b])] - truth[t]))
            for b, t in pairs.items()]
    assert max(errs) < 0.1 and float(np.mean(errs)) < 0.05, errs
    assert skel.names == direct.skeleton.names
    same = _dense(via).argmax(axis=1) == _dense(direct).argmax(axis=1)
    assert same.mean() > 0.85
    glb = via.artifacts["rigged.glb"]
    assert_clean(validate(glb, tmp_path))
    doc = pygltflib.GLTF2.load_from_bytes(glb)
    positions = doc.accessors[doc.meshes[0].primitives[0].attributes.POSITION]
    assert positions.count == len(direct.mesh.vertices)


def test_below_work_vertices_nothing_changes() -> None:
    direct = _run(0)
    same = _run(len(direct.mesh.vertices))
    assert "proxy" not in same.diagnostics and same.working_mesh is None
    for name in ("rigged.glb", "skeleton.json", "ragdoll.json", "ragdoll.xml"):
        assert same.artifacts[name] == direct.artifacts[name], name


@pytest.mark.parametrize("value", [1, 999])
def test_a_tiny_work_size_is_refused(value: int) -> None:
    with pytest.raises(pydantic.ValidationError, match="work_vertices"):
        PipelineOptions(work_vertices=value)
    assert PipelineOptions(work_vertices=0).work_vertices == 0


def test_the_proxy_cell_follows_the_mesh_not_its_units() -> None:
    """The same figure in centimetres gets the same proxy, 100 times larger."""
    base = _run(0).mesh
    cm = trimesh.Trimesh(base.vertices * 100.0, base.faces, process=False)
    from autoragdoll.pipeline import mesh_io

    mesh = mesh_io.load_mesh(io.BytesIO(cm.export(file_type="glb")).getvalue(), file_type="glb",
                             options=PipelineOptions())
    a, b = proxy.build(base, WORK), proxy.build(mesh, WORK)
    assert len(a.mesh.vertices) == len(b.mesh.vertices)
    assert np.isclose(b.size, 100.0 * a.size, rtol=1e-6)


def test_progress_counts_the_proxys_stages_and_never_goes_back() -> None:
    calls: list[tuple[str, int, int]] = []

    def hook(stage: str, index: int, total: int, fraction: float = 0.0) -> None:
        calls.append((stage, index, total))

    run_pipeline(MeshSource(_glb(), "glb"), PipelineOptions(work_vertices=WORK,
                                                            physics_preview=False),
                 progress=hook)
    firsts = {}
    for stage, index, total in calls:
        firsts.setdefault(stage, (index, total))
    order = sorted(firsts, key=lambda s: firsts[s][0])
    assert order[:2] == ["mesh_loading", "proxy"] and "transfer" in order
    totals = {t for _, _, t in calls[1:]}  # the first call precedes the proxy's decision
    assert len(totals) == 1 and max(i for _, i, _ in calls) == totals.pop() - 1
    assert all(b[1] >= a[1] for a, b in zip(calls[:-1], calls[1:], strict=True))


def test_a_cell_whose_faces_all_collapse_joins_its_nearest_neighbour() -> None:
    """Vertex 5 is alone in its cell and each of its faces has two corners in one other
    cell, so no face of the proxy would reach it: it joins the nearest referenced cell
    of its body, and every proxy vertex is a corner of a face."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [1.1, 1.1, 0], [1.2, 1.0, 0],
                  [9, 9, 9]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    comp = np.zeros(len(v), np.int64)
    cell = np.array([0, 1, 2, 3, 3, 4, 5])  # vertex 6 touches no face: its own body below
    comp[6] = 1
    out, count = proxy._adopt_orphans(v, comp, faces, cell, 6)
    assert count == 4
    assert out[5] == out[3] == out[4]  # vertex 5 joined the cell of 3 and 4, its nearest
    assert len({out[0], out[1], out[2], out[3]}) == 4
    assert out[6] == out[3]  # a body with no face left joins the nearest cell of any body
    assert set(np.unique(out[faces])) == set(range(count))


def test_a_proxy_of_a_real_scan_leaves_no_vertex_without_faces(shared_models: Path) -> None:
    """At this size a cell of horse.ply keeps one vertex whose faces all collapse; left
    faceless it made the heat system singular ("Factor is exactly singular")."""
    path = shared_models / "horse.ply"
    from autoragdoll.pipeline import mesh_io

    mesh = mesh_io.load_mesh(path.read_bytes(), file_type="ply", options=PipelineOptions())
    px = proxy.build(mesh, 19_394)
    referenced = np.zeros(len(px.mesh.vertices), bool)
    referenced[px.mesh.faces.ravel()] = True
    assert referenced.all()
    res = run_pipeline(MeshSource(path.read_bytes(), "ply"),
                       PipelineOptions(work_vertices=19_394, physics_preview=False))
    assert len(res.skin.weights) == len(mesh.vertices)
    assert np.allclose(res.skin.weights.sum(axis=1), 1.0)
