"""Chordal axis: pruning is stable across mesh sizes, biped torsos get a spine, no cycles."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from autoragdoll.pipeline import chordal_axis, projection, samples, silhouette, triangulation
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import ChordalAxis

OPTS = PipelineOptions()


def _axis(name: str, segments: int, **opts: object) -> ChordalAxis:
    options = PipelineOptions.model_validate(opts)
    mesh = samples.to_mesh(samples.make(name, segments=segments))
    proj = projection.run(mesh, options=options)
    sil = silhouette.run(mesh, proj, options=options)
    tri = triangulation.run(sil, options=options)
    return chordal_axis.run(tri, sil, up_alignment=float(abs(mesh.up @ proj.basis[1])),
                            options=options)


def _graph(axis: ChordalAxis) -> nx.MultiGraph:
    g = nx.MultiGraph()
    g.add_nodes_from(range(len(axis.nodes)))
    g.add_edges_from(axis.branch_nodes.tolist())
    return g


@pytest.mark.parametrize("segments", [12, 24, 64])
def test_t_pose_has_five_limbs_at_every_mesh_size(segments: int) -> None:
    axis = _axis("humanoid", segments)
    assert int(np.sum(axis.node_degree == 1)) == 5
    assert axis.diagnostics["humanoid"]
    assert axis.spine.any()
    assert axis.branches_before_pruning >= 2 * 5  # the raw axis has spurious branches
    roles = {r for r in axis.node_role if r}
    assert {"pelvis", "chest", "neck", "head", "foot_l", "foot_r"} <= roles


def test_without_pruning_the_axis_is_noisy() -> None:
    pruned = _axis("humanoid", 24)
    raw = _axis("humanoid", 24, prune_min_edges=0)
    assert raw.branches_before_pruning == pruned.branches_before_pruning
    assert raw.branches_before_pruning >= 12


@pytest.mark.parametrize("name", ["humanoid", "quadruped", "octopus", "akimbo"])
def test_axis_is_one_tree_with_consistent_degrees(name: str) -> None:
    axis = _axis(name, 24)
    g = _graph(axis)
    assert nx.is_connected(g)
    assert g.number_of_edges() == g.number_of_nodes() - 1  # a tree: no cycle survives
    degree = np.array([g.degree(n) for n in range(len(axis.nodes))])
    assert (degree == axis.node_degree).all()
    for b, pts in enumerate(axis.branches):
        a, z = axis.branch_nodes[b]
        assert np.allclose(pts[0], axis.nodes[a], atol=1e-9)
        assert np.allclose(pts[-1], axis.nodes[z], atol=1e-9)
        assert (axis.branch_radius[b] >= 0).all() and len(axis.branch_radius[b]) == len(pts)


def test_quadruped_and_octopus_are_not_taken_for_bipeds() -> None:
    assert not _axis("quadruped", 24).diagnostics["humanoid"]
    assert not _axis("octopus", 24).diagnostics["humanoid"]


def test_spine_runs_up_the_middle_of_a_wide_torso() -> None:
    """The sample's torso (0.5 m wide, 0.6 m tall) is the report's Sinbad case."""
    axis = _axis("humanoid", 24)
    spine = np.concatenate([b for b, s in zip(axis.branches, axis.spine, strict=True) if s])
    assert np.ptp(spine[:, 1]) > 0.4  # runs up, not sideways
    assert np.abs(spine[:, 0]).max() < 0.05  # on the mid-line


@pytest.mark.parametrize("turn_deg", [-3.0, -1.5, -0.5, 0.5, 1.5, 3.0])
def test_a_stalks_rounded_ends_are_no_limbs_from_any_nearby_view(turn_deg: float) -> None:
    """A lying stalk of capsules (2 m, radius 15 cm, its far end bent 30 cm aside) seen a
    few degrees either side of its best view: each rounded end's outline forks the axis
    toward two corners, legs about 17 cm long from a fork only 7.5 cm from the outline. The
    body is 30 cm wide just beside the fork, so each fork loses a leg and the axis is one
    branch from end to end (the fork's own distance to the outline kept all four legs)."""
    from scipy.spatial.transform import Rotation

    from autoragdoll.pipeline import mesh_io
    from autoragdoll.pipeline.results import Projection, frozen_array
    from tests.pipeline.test_end_joints import _stalk

    opts = PipelineOptions()
    glb = _stalk([(0.0, 0.15, 0.0), (1.0, 0.15, 0.0), (2.0, 0.15, 0.3)], 0.15)
    mesh = mesh_io.load_mesh(glb, file_type="glb", options=opts)
    up, v = np.asarray(mesh.up), np.asarray(mesh.vertices)
    best = projection.run(mesh, options=opts)
    basis = best.basis @ Rotation.from_rotvec(np.deg2rad(turn_deg) * up).as_matrix().T
    view = Projection(basis=frozen_array(basis), points=frozen_array(v @ basis[:2].T),
                      depth=frozen_array(v @ basis[2]), area=best.area, pca_area=best.pca_area)
    sil = silhouette.run(mesh, view, options=opts)
    tri = triangulation.run(sil, options=opts)
    axis = chordal_axis.run(tri, sil, up_alignment=float(abs(up @ basis[1])), options=opts)
    assert len(axis.branches) == 1
    ends = np.array([axis.branches[0][0], axis.branches[0][-1]])
    assert np.linalg.norm(ends[0] - ends[1]) > 1.8  # it runs from end to end
