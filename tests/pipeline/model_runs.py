"""One cached full pipeline run per real model, shared by the model sweep tests."""

from __future__ import annotations

import functools
from pathlib import Path

from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import PipelineResult
from tests.conftest import SHARED_MODELS

HUMANOIDS = ("cesiumman.glb", "sinbad.glb", "smpl_man_tpose.obj", "homer.obj", "knight_low.off",
             "rignet_9477_girl.obj", "robot_expressive.glb", "elephant.obj", "armadillo.obj",
             "armadillo_low.obj")
QUADRUPEDS = ("cow.off", "horse.ply", "camel.obj", "fox.glb")
# Models whose file is not +Y up (checked by where the hooves are); a user passes --up-axis.
UP_AXES = {"horse.ply": "+z"}
# Metres per file unit for models not in metres (as a user passes --unit-scale), chosen so
# each stands at a plausible real height; the physics checks then run at real size.
UNIT_SCALES = {
    "camel.obj": 0.026,  # 2.0 m
    "coffee_cup.obj": 0.0017,  # 0.10 m
    "elephant.obj": 0.024,  # 3.1 m
    "fox.glb": 0.01,  # centimetres (MANIFEST): 0.79 m
    "ogre.obj": 0.06,  # 1.9 m
    "riggedsimple.glb": 0.1,  # 0.92 m
    "robot_expressive.glb": 0.35,  # 1.6 m
    "scorpion_low.obj": 0.02,  # 0.13 m
    "sinbad.glb": 0.124,  # 1.8 m
    "teapot.obj": 0.05,  # 0.16 m
}


def model_options(name: str) -> PipelineOptions:
    """The options a user gives this model: its up axis and unit."""
    return PipelineOptions(up_axis=UP_AXES.get(name, "+y"), unit_scale=UNIT_SCALES.get(name, 1.0))


@functools.cache
def run_model(name: str) -> PipelineResult:
    path: Path = SHARED_MODELS / name
    data = path.read_bytes()
    return run_pipeline(MeshSource(data, path.suffix.lstrip(".")), model_options(name))
