"""Skeleton stability: the same surface, tessellated or placed differently, should get the
same skeleton.

Run from the repository root: ``python -m bench.bench_stability`` (``--models a.obj,b.glb``
for a subset of ../shared/models). For each model it rigs the file as it is, then two
variants, and prints the chamfer distance between the variant's joints and the original's
(mapped back into the original's frame), as a share of the model's height:

- ``subdivided``: every triangle split in four at its edge midpoints (the same surface,
  four times the vertices; what a re-export at another level of detail does);
- ``moved``: turned 37 degrees about the up axis, scaled by 2.5 and shifted (the
  pipeline's frame comes from the mesh, so this should change nothing).

It also prints each variant's joint count and classification, then the means.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"
SIDECARS = (".tgf", "_rig.txt", ".md")
TURN_DEG = 37.0
SCALE = 2.5
SHIFT = np.array([0.3, -1.2, 4.0])


def _options(name: str) -> PipelineOptions:
    """The options the model tests use (tests/pipeline/model_runs.py), preview and proxy off."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.pipeline.model_runs import model_options

    opts: PipelineOptions = model_options(name)
    return opts.model_copy(update={"physics_preview": False, "work_vertices": 0})


def _as_loaded(opts: PipelineOptions, up: np.ndarray) -> PipelineOptions:
    """Options for a variant made from the loaded mesh: already in metres, up along ``up``."""
    k = int(np.argmax(np.abs(up)))
    axis = ("+" if up[k] > 0 else "-") + "xyz"[k]
    return opts.model_copy(update={"unit_scale": 1.0, "up_axis": axis})


def _rig(data: bytes, fmt: str, opts: PipelineOptions) -> Any:
    return run_pipeline(MeshSource(data, fmt), opts)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between two joint sets."""
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    return 0.5 * float(d.min(axis=1).mean() + d.min(axis=0).mean())


def _moved(tm: trimesh.Trimesh, up: np.ndarray) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The mesh turned about ``up``, scaled and shifted, and the 4x4 that maps it back."""
    m = trimesh.transformations.rotation_matrix(np.deg2rad(TURN_DEG), up)
    m[:3, :3] *= SCALE
    m[:3, 3] = SHIFT
    out = tm.copy()
    out.apply_transform(m)
    return out, np.linalg.inv(m)


def measure(path: Path) -> dict[str, Any]:
    """Chamfer (share of height), joint count and class for the model and its variants."""
    opts = _options(path.name)
    base = _rig(path.read_bytes(), path.suffix[1:], opts)
    up = np.asarray(base.mesh.up, np.float64)
    height = float(np.ptp(base.mesh.vertices @ up))
    joints = np.asarray(base.skeleton.positions, np.float64)
    tm = trimesh.Trimesh(np.asarray(base.mesh.vertices), np.asarray(base.mesh.faces), process=False)
    opts = _as_loaded(opts, up)
    row: dict[str, Any] = {"model": path.name, "joints": len(joints),
                           "class": base.diagnostics["skeleton"]["classification"]["kind"]}
    fine = _rig(tm.subdivide().export(file_type="glb"), "glb", opts)
    row["subdivided"] = chamfer(np.asarray(fine.skeleton.positions), joints) / height
    row["subdivided_joints"] = len(fine.skeleton.names)
    moved, back = _moved(tm, up)
    res = _rig(moved.export(file_type="glb"), "glb", opts)
    p = np.asarray(res.skeleton.positions, np.float64) @ back[:3, :3].T + back[:3, 3]
    row["moved"] = chamfer(p, joints) / height
    row["moved_joints"] = len(res.skeleton.names)
    row["moved_class"] = res.diagnostics["skeleton"]["classification"]["kind"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", help="comma-separated file names in ../shared/models")
    args = ap.parse_args()
    if not MODELS.is_dir():
        raise SystemExit(f"no models at {MODELS}")
    names = args.models.split(",") if args.models else sorted(
        p.name for p in MODELS.iterdir() if p.is_file() and not p.name.endswith(SIDECARS))
    print(f"{'model':>22s} {'class':>9s} {'joints':>6s} {'subdivided':>10s} {'joints':>6s}"
          f" {'moved':>7s} {'joints':>6s} {'class':>9s}")
    rows = []
    for name in names:
        r = measure(MODELS / name)
        rows.append(r)
        print(f"{r['model']:>22s} {r['class']:>9s} {r['joints']:6d} {100 * r['subdivided']:9.2f}%"
              f" {r['subdivided_joints']:6d} {100 * r['moved']:6.2f}% {r['moved_joints']:6d}"
              f" {r['moved_class']:>9s}", flush=True)
    print(f"mean chamfer / H: subdivided {100 * np.mean([r['subdivided'] for r in rows]):.2f}%,"
          f" moved {100 * np.mean([r['moved'] for r in rows]):.2f}%")


if __name__ == "__main__":
    main()
