"""Body plan, humanBones and facing on the real models in ../shared/models (skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest

from autoragdoll.pipeline.biped_template import REQUIRED
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from tests.conftest import require_shared_models
from tests.pipeline.model_runs import (
    HUMANOIDS,
    QUADRUPEDS,
    SHARED_MODELS,
    model_options,
    run_model,
)


@pytest.mark.parametrize("name", HUMANOIDS)
def test_humanoid_is_a_biped_with_every_required_bone(name: str) -> None:
    require_shared_models()
    skel = run_model(name).skeleton
    assert skel.classification == "biped", skel.diagnostics["classification"]
    assert set(REQUIRED) <= set(skel.humanoid)
    assert skel.forward is not None and abs(float(skel.forward @ skel.up)) < 1e-6
    left = np.cross(skel.up, skel.forward)
    pos = {b: skel.positions[skel.names.index(n)] for b, n in skel.humanoid.items()}
    hips = pos["hips"]
    for bone in ("Hand", "Foot", "UpperArm", "UpperLeg"):
        assert (pos["left" + bone] - hips) @ left > 0 > (pos["right" + bone] - hips) @ left, bone
    h = {b: float(p @ skel.up) for b, p in pos.items()}
    assert h["head"] > h["neck"] > h["spine"] > h["hips"] > h["leftLowerLeg"] > h["leftFoot"]


@pytest.mark.parametrize("name", QUADRUPEDS)
def test_quadruped_is_classified_and_gets_four_named_legs(name: str) -> None:
    require_shared_models()
    skel = run_model(name).skeleton
    assert skel.classification == "quadruped", skel.diagnostics["classification"]
    for leg in ("front_left", "front_right", "hind_left", "hind_right"):
        assert {f"{leg}_upper", f"{leg}_lower", f"{leg}_foot"} <= set(skel.quadruped)
    assert {"pelvis", "chest", "head"} <= set(skel.quadruped)


@pytest.mark.parametrize("seed", [1, 2])
def test_quadrupeds_stay_quadrupeds_whatever_the_seed(seed: int) -> None:
    """The seed moves the view search among near-tied directions; a long body's side look
    makes the view, and so the body plan and joint count, the same on every seed."""
    require_shared_models()
    for name in ("cow.off", "camel.obj"):
        base = run_model(name).skeleton
        path = SHARED_MODELS / name
        opts = model_options(name).model_copy(update={"seed": seed, "physics_preview": False})
        skel = run_pipeline(MeshSource(path.read_bytes(), path.suffix[1:]), opts).skeleton
        assert skel.classification == base.classification == "quadruped", name
        assert len(skel.names) == len(base.names), name
