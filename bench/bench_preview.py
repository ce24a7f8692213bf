"""Physics preview quality and cost: how deep the drop sinks into the floor, how far joints
pass their limits, when it comes to rest, and its CPU time.

Run from the repository root: ``python -m bench.bench_preview`` (``--models a.obj,b.glb`` for
a subset of ../shared/models, ``--sizes`` for the procedural humanoid's bench sizes). Each
mesh is rigged (preview off, the options the model tests use), then its drop is simulated
once with a monitor on every step (:func:`preview.run`'s ``monitor``: the same states) and
``--reps`` times without, for the CPU time (median). Per mesh it prints:

- ``pen%``: the deepest floor contact over every step, as a share of the model's height;
- ``over``: the largest angle (degrees) by which a limited hinge passed its range;
- ``rest``: the time the drop came to rest (``-``: never), ``steps`` simulated, whether the
  end state is finite, MuJoCo's warnings and the preview's CPU milliseconds,

then the medians and maxima over the meshes. Compare two versions by running each.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from autoragdoll.pipeline import preview
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import Mesh, Ragdoll, Skeleton

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"
SIDECARS = (".tgf", "_rig.txt", ".md")
SIZES = (1_000, 10_000, 50_000)


class Extremes:
    """A preview monitor: the deepest floor contact and largest hinge limit overshoot."""

    def __init__(self) -> None:
        self.depth, self.overshoot = 0.0, 0.0
        self.floor = -1
        self.adr = np.zeros(0, np.int64)
        self.low, self.high = np.zeros(0), np.zeros(0)

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        if self.floor < 0:
            self.floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
            hinge = np.flatnonzero((model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
                                   & (model.jnt_limited == 1))
            self.adr = model.jnt_qposadr[hinge]
            self.low, self.high = model.jnt_range[hinge, 0], model.jnt_range[hinge, 1]
        if data.ncon:
            c = data.contact[: data.ncon]
            on = (c.geom[:, 0] == self.floor) | (c.geom[:, 1] == self.floor)
            if on.any():
                self.depth = max(self.depth, float(-c.dist[on].min()))
        q = data.qpos[self.adr]
        past = np.maximum(q - self.high, self.low - q)
        self.overshoot = max(self.overshoot, float(past.max(initial=0.0)))


def measure(mesh: Mesh, skel: Skeleton, doll: Ragdoll, reps: int) -> dict[str, Any]:
    """One mesh's row (see the module docstring)."""
    up = np.asarray(doll.up, np.float64)
    height = float(np.ptp(np.asarray(mesh.vertices, np.float64) @ (up / np.linalg.norm(up))))
    seen = Extremes()
    d = preview.run(mesh, skel, doll, monitor=seen).diagnostics
    cpu = []
    for _ in range(reps):
        t = time.process_time()
        preview.run(mesh, skel, doll)
        cpu.append(time.process_time() - t)
    return {"pen%": 100.0 * seen.depth / height, "over": float(np.degrees(seen.overshoot)),
            "rest": d["rest_time"], "steps": d["steps"], "finite": d["finite"],
            "warnings": d["warnings"], "ms": 1e3 * float(np.median(cpu)) if cpu else 0.0}


def _model_options(name: str) -> PipelineOptions:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.pipeline.model_runs import model_options

    opts: PipelineOptions = model_options(name)
    return opts


def _meshes(models: list[str], sizes: list[int]) -> list[tuple[str, MeshSource,
                                                                PipelineOptions]]:
    """The dev models, then bench_pipeline's humanoid GLBs of the given sizes."""
    from bench.bench_pipeline import _make_mesh

    out = []
    for name in models:
        path = MODELS / name
        out.append((name, MeshSource(path.read_bytes(), path.suffix[1:]), _model_options(name)))
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            glb, _ = _make_mesh(n, "humanoid", Path(tmp))
            out.append((f"humanoid_{n}", MeshSource(glb.read_bytes(), "glb"), PipelineOptions()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", help="comma-separated file names in ../shared/models "
                    "(default: all; '' for none)")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)),
                    help="procedural humanoid vertex counts ('' for none)")
    ap.add_argument("--reps", type=int, default=3, help="timed runs per mesh (median)")
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    args = ap.parse_args()
    if args.models is None:
        models = sorted(p.name for p in MODELS.iterdir()
                        if p.is_file() and not p.name.endswith(SIDECARS)) if MODELS.is_dir() else []
    else:
        models = [m for m in args.models.split(",") if m]
    sizes = [int(s) for s in args.sizes.split(",") if s]
    print(f"{'mesh':>22s} {'pen%':>6s} {'over':>6s} {'rest':>5s} {'steps':>6s} {'finite':>6s}"
          f" {'warn':>4s} {'ms':>7s}")
    rows = []
    for name, source, opts in _meshes(models, sizes):
        res = run_pipeline(source, opts.model_copy(update={"physics_preview": False}))
        r = {"mesh": name, **measure(res.mesh, res.skeleton, res.ragdoll, args.reps)}
        rows.append(r)
        rest = "-" if r["rest"] is None else f"{r['rest']:.2f}"
        print(f"{name:>22s} {r['pen%']:6.3f} {r['over']:6.2f} {rest:>5s} {r['steps']:6d}"
              f" {str(r['finite']):>6s} {r['warnings']:4d} {r['ms']:7.1f}", flush=True)
    if rows:
        pen, over = [r["pen%"] for r in rows], [r["over"] for r in rows]
        rests = [preview.PREVIEW_SECONDS if r["rest"] is None else r["rest"] for r in rows]
        print(f"penetration % of height: median {np.median(pen):.3f}, max {max(pen):.3f}; "
              f"limit overshoot deg: median {np.median(over):.2f}, max {max(over):.2f}; "
              f"rest: median {np.median(rests):.2f} s, {sum(r['rest'] is not None for r in rows)}"
              f"/{len(rows)} at rest; steps {sum(r['steps'] for r in rows)}; "
              f"all finite {all(r['finite'] for r in rows)}; "
              f"ms {sum(r['ms'] for r in rows):.0f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
