"""Blender (Debian's ``blender``, run headless) imports rigged.glb and preview.glb as an
armature with our joints, a mesh whose vertex groups carry our skin weights, and actions.
Outside CI a missing Blender skips with that reason; in CI (.ci/run installs it) it fails."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.export.gltf import float32_weights, up_rotation
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline
from autoragdoll.pipeline.results import PipelineResult

PROBE = Path(__file__).resolve().parent / "blender" / "probe.py"
BLENDER_TIMEOUT_S = 180
WEIGHT_TOL = 1e-5
POSITION_TOL = 1e-5


def _blender() -> str:
    path = shutil.which("blender")
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("blender is not installed (.ci/run installs Debian's blender)")
        pytest.skip("blender is not installed (Debian package blender; .ci/run installs it in CI)")
    return path


@cache
def _result(name: str) -> PipelineResult:
    return run_pipeline(samples.to_mesh(samples.make(name)), PipelineOptions())


def _import(glb: bytes, tmp: Path, stem: str) -> dict[str, Any]:
    src, out = tmp / f"{stem}.glb", tmp / f"{stem}.json"
    src.write_bytes(glb)
    # Debian's Blender runs on the system Python (and its python3-numpy); it finds its Python
    # home through PATH, so ours (pyenv, a venv) must not come first.
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "PYENV", "VIRTUAL_ENV"))}
    env["PATH"] = "/usr/bin:/bin"
    done = subprocess.run([_blender(), "--background", "--factory-startup", "--python-exit-code", "1",
                           "--python", str(PROBE), "--", str(src), str(out)], capture_output=True,
                          text=True, timeout=BLENDER_TIMEOUT_S, env=env)
    assert done.returncode == 0 and out.is_file(), done.stdout[-3000:] + done.stderr[-3000:]
    return dict(json.loads(out.read_text()))


def _one(doc: dict[str, Any], kind: str) -> dict[str, Any]:
    found = [o for o in doc["objects"] if o["type"] == kind]
    assert len(found) == 1, [o["name"] for o in found]
    return found[0]


def _check_rig(doc: dict[str, Any], result: PipelineResult) -> None:
    skel, skin, mesh = result.skeleton, result.skin, result.mesh
    assert skin is not None
    arm, body = _one(doc, "ARMATURE"), _one(doc, "MESH")
    assert sorted(arm["bones"]) == sorted(skel.names) and len(arm["bones"]) == len(skel.names)
    parents = {n: None if p < 0 else skel.names[p] for n, p in zip(skel.names, skel.parents.tolist(),
                                                                   strict=True)}
    assert dict(zip(arm["bones"], arm["bone_parents"], strict=True)) == parents
    assert ["ARMATURE", arm["name"]] in body["modifiers"]
    # Blender is Z up: glTF (x, y, z) -> (x, -z, y); vertices keep their order.
    rot = up_rotation(np.asarray(mesh.up, np.float64))
    ours = (np.asarray(mesh.vertices, np.float64) @ rot.T).astype(np.float32)
    co = np.asarray(body["co"], np.float64)
    assert co.shape == ours.shape
    assert np.allclose(co, np.column_stack([ours[:, 0], -ours[:, 2], ours[:, 1]]), atol=POSITION_TOL)
    joints, weights = float32_weights(np.asarray(skin.joints, np.int64), skin.weights)
    expected = [{skel.names[j]: float(w) for j, w in zip(js, ws, strict=True) if w > 0}
                for js, ws in zip(joints.tolist(), weights.tolist(), strict=True)]
    worst = 0.0
    for got, want in zip(body["weights"], expected, strict=True):
        assert set(got) == set(want)
        worst = max(worst, max(abs(got[k] - want[k]) for k in want))
    assert worst < WEIGHT_TOL
    assert set(body["groups"]) <= set(skel.names)


@pytest.mark.parametrize("name", ["humanoid", "quadruped"])
def test_blender_imports_rigged_glb(name: str, tmp_path: Path) -> None:
    result = _result(name)
    doc = _import(result.artifacts["rigged.glb"], tmp_path, "rigged")
    _check_rig(doc, result)
    (action,) = doc["actions"]
    assert action["name"].startswith("limb_wave")
    bones = {re.match(r'pose\.bones\["(.+)"\]', f[0]).group(1) for f in action["fcurves"]}  # type: ignore[union-attr]
    assert bones and bones <= set(result.skeleton.names)
    assert action["range"][1] - action["range"][0] == pytest.approx(2.0 * doc["fps"], abs=1.0)


def test_blender_imports_preview_glb(tmp_path: Path) -> None:
    result = _result("humanoid")
    doc = _import(result.artifacts["preview.glb"], tmp_path, "preview")
    _check_rig(doc, result)
    (action,) = doc["actions"]
    assert action["name"].startswith("ragdoll_drop")
    curves = {(re.match(r'pose\.bones\["(.+)"\]\.(\w+)', f[0]).groups(), f[1])  # type: ignore[union-attr]
              for f in action["fcurves"]}
    for joint in result.skeleton.names:
        for prop, size in (("location", 3), ("rotation_quaternion", 4)):
            assert all(((joint, prop), k) in curves for k in range(size)), (joint, prop)
    assert action["range"][1] - action["range"][0] == pytest.approx(3.0 * doc["fps"], abs=1.0)
