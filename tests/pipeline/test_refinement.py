"""Lifting by ray casting: each axis point's depth is the middle of one span a ray spends
inside the body, chosen so that a branch's depth stays continuous."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import trimesh

from autoragdoll.pipeline import refinement
from autoragdoll.pipeline.geometry import RigSurface
from autoragdoll.pipeline.mesh_io import load_mesh
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Projection, frozen_array


def _box(lo: list[float], hi: list[float]) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=np.subtract(hi, lo))
    box.apply_translation(np.add(lo, hi) / 2.0)
    return box


def _two_legs() -> RigSurface:
    """Seen along +z: a near leg (z 0..0.3) that narrows to 0.05 deep over x 1.5..2.5, in
    front of a far leg 1 m deep (z 1..2), both along x at y = 0."""
    near = [_box([0, -0.1, 0], [1.5, 0.1, 0.3]), _box([1.5, -0.1, 0.1], [2.5, 0.1, 0.15]),
            _box([2.5, -0.1, 0], [4, 0.1, 0.3])]
    far = _box([0, -0.1, 1], [4, 0.1, 2])
    parts = trimesh.util.concatenate([*near, far])
    data = parts.export(file_type="ply")
    mesh = load_mesh(data, file_type="ply", options=PipelineOptions())
    every = np.ones(len(mesh.vertices), bool)  # both legs rigged (the loader keeps one body)
    return RigSurface.build(replace(mesh, rig_mask=frozen_array(every, np.bool_)))


def test_a_near_leg_that_narrows_is_followed_not_swapped_for_the_far_one() -> None:
    """Where the near leg is under a quarter as deep as the far one, its span is 'thin'; the
    point-by-point rule jumped to the far leg there (a zigzag between the legs). The lifted
    branch now stays on the near leg along its whole length, and the far track stays on the
    far leg."""
    rig = _two_legs()
    proj = Projection(basis=np.eye(3), points=np.zeros((0, 2)), depth=np.array([0.0, 2.0]),
                      area=1.0, pca_area=1.0)
    x = np.linspace(0.2, 3.8, 19)
    pts = np.stack([x, np.zeros_like(x)], axis=1)
    (first, second, two), = refinement._intervals(rig, proj, [pts])
    assert np.all(first < 0.35), first  # on the near leg (its spans' middles 0.125..0.15)
    assert two.mean() >= refinement.SPLIT_SHARE  # the leaf is split into its two legs
    assert np.all(second > 1.0), second
