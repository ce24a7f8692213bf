"""Body plan, humanBones and facing on the real models in ../shared/models (skipped when absent)."""

from __future__ import annotations

import numpy as np
import pytest

from autoragdoll.pipeline.biped_template import REQUIRED
from tests.conftest import require_shared_models
from tests.pipeline.model_runs import HUMANOIDS, QUADRUPEDS, run_model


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
