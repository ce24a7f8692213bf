"""The ``autoragdoll`` command line: sample, rig, options flags and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

from autoragdoll.service.cli import main


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "autoragdoll.service.cli", *args], capture_output=True,
                          text=True, timeout=300, check=False)


@pytest.fixture(scope="module")
def rigged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("cli")
    assert main(["sample", "humanoid", "-o", str(root / "h.glb")]) == 0
    assert main(["rig", str(root / "h.glb"), "-o", str(root / "out"), "--debug-images",
                 "--shape", "box", "--total-mass", "80"]) == 0
    return root / "out"


def test_rig_writes_every_artifact(rigged: Path) -> None:
    for name in ("skeleton.json", "timings.json", "diagnostics.json", "ragdoll.json",
                 "ragdoll.xml", "rigged.glb"):
        assert (rigged / name).stat().st_size > 0
    skel = json.loads((rigged / "skeleton.json").read_text())
    schema = json.loads((Path(__file__).resolve().parents[2] / "openapi" /
                         "skeleton.schema.json").read_text())
    jsonschema.validate(skel, schema)
    names = [j["name"] for j in skel["joints"]]
    assert len(set(names)) == len(names)
    assert max(skel["vertex_segments"]) < len(names)
    assert skel["root"] == "pelvis" and skel["up_axis"] == "+y"
    assert sum(j["parent"] is None for j in skel["joints"]) == 1
    assert all(j["parent"] in names for j in skel["joints"] if j["parent"] is not None)
    timings = json.loads((rigged / "timings.json").read_text())
    assert abs(sum(timings["stages"].values()) - timings["total"]) < 1e-3
    diag = json.loads((rigged / "diagnostics.json").read_text())
    assert diag["skeleton"]["joints_inside"] == 1.0
    assert set(diag["triangles"]) == {"junction", "sleeve", "terminal", "isolated"}
    assert diag["branches_before_pruning"] > diag["branches_after_pruning"]


def test_option_flags_reach_the_pipeline(rigged: Path) -> None:
    doll = json.loads((rigged / "ragdoll.json").read_text())
    assert {b["shape"]["type"] if isinstance(b["shape"], dict) else b["shape"]
            for b in doll["bodies"]} <= {"box", "sphere"}
    assert sum(b["mass"] for b in doll["bodies"]) == pytest.approx(80.0, rel=1e-3)


def test_debug_images_are_written(rigged: Path) -> None:
    pics = {p.name for p in (rigged / "debug").iterdir()}
    for stem in ("silhouette", "triangulation", "chordal_axis", "skeleton", "decomposition",
                 "bodies"):
        assert f"{stem}.svg" in pics and f"{stem}.png" in pics


@pytest.mark.parametrize(("content", "suffix", "code"), [
    (b"", ".obj", "empty-mesh"),
    (b"\x00\x01garbage" * 50, ".glb", "unreadable-mesh"),
    (b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", ".obj", "invalid-geometry"),
    (b"solid x\nendsolid x\n", ".fbx", "unsupported-format"),
])
def test_bad_input_exits_nonzero_with_one_line(tmp_path: Path, content: bytes, suffix: str,
                                               code: str) -> None:
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(content)
    res = _run("rig", str(bad), "-o", str(tmp_path / "out"))
    assert res.returncode != 0
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("autoragdoll:")]
    assert len(lines) == 1 and code in lines[0], res.stderr
    assert not (tmp_path / "out" / "skeleton.json").exists()


def test_missing_file_and_bad_option_are_one_line_errors(tmp_path: Path) -> None:
    res = _run("rig", str(tmp_path / "nope.obj"), "-o", str(tmp_path))
    assert res.returncode != 0 and "no such file" in res.stderr
    res = _run("rig", str(tmp_path / "nope.obj"), "-o", str(tmp_path), "--options", '{"x": 1}')
    assert res.returncode != 0 and res.stderr.count("\n") == 1
