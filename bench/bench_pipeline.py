"""Whole-pipeline cost per mesh size and ray backend, against a bare trimesh load.

Run from the repository root: ``python -m bench.bench_pipeline``. For each size (about 1k,
10k, 50k, 200k, 500k and 1M vertices of the procedural humanoid, written as GLB; above the
default ``work_vertices`` the pipeline rigs a clustered proxy) and each ray
backend it runs ``run_pipeline`` on the file's bytes in a fresh child process pinned to one
core (one BLAS thread), after one warm-up run on a tiny mesh (imports and first calls are
not counted), and prints one row: every stage's seconds, the total, the child's
peak RSS, microseconds per vertex, the time trimesh takes just to load the same file, and
the ratio of the two (the figure that holds across machines). With ``--cpu`` every time is
the process's CPU seconds instead of wall seconds (for a machine shared with other work).

With ``--model PATH`` the meshes are a real one (any format trimesh reads) and its midpoint
subdivisions (each triangle split in four: the same surface, four times the vertices), the
one nearest each size; a row's ``verts`` says what it got.

``embree`` is the default install's fast path; ``fallback`` runs the same child with
``embreex`` hidden (its import fails), so the numpy grid backend is what really runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SIZES = (1_000, 10_000, 50_000, 200_000, 500_000, 1_000_000)
BACKENDS = ("embree", "fallback")
VERTICES_PER_SEGMENT2 = 7.4  # the humanoid's vertex count is about this times segments^2


def _make_mesh(target: int, figure: str, folder: Path) -> tuple[Path, int]:
    """A GLB of the procedural figure with the vertex count closest to ``target`` (within
    the default ``max_vertices``)."""
    from autoragdoll.pipeline import samples
    from autoragdoll.pipeline.options import PipelineOptions

    limit = PipelineOptions().max_vertices

    seg = max(6, round((target / VERTICES_PER_SEGMENT2) ** 0.5))
    best: tuple[int, int, object] | None = None
    for s in (seg - 2, seg - 1, seg, seg + 1):
        tm = samples.make(figure, segments=s).mesh
        n = len(tm.vertices)
        if n <= limit and (best is None or abs(n - target) < abs(best[0] - target)):
            best = (n, s, tm)
    assert best is not None
    path = folder / f"{figure}_{target}.glb"
    path.write_bytes(best[2].export(file_type="glb"))  # type: ignore[attr-defined]
    return path, best[0]


def _subdivided(model: Path, target: int, folder: Path) -> tuple[Path, int]:
    """A GLB of ``model`` subdivided the number of times that brings it nearest ``target``
    vertices (within the default ``max_vertices``)."""
    import trimesh

    from autoragdoll.pipeline.options import PipelineOptions

    limit = PipelineOptions().max_vertices
    tm = trimesh.load(model, force="mesh")
    best = tm
    while len(tm.vertices) < target:
        tm = tm.subdivide()
        if len(tm.vertices) > limit:
            break
        if abs(len(tm.vertices) - target) < abs(len(best.vertices) - target):
            best = tm
    path = folder / f"{model.stem}_{target}.glb"
    path.write_bytes(best.export(file_type="glb"))  # type: ignore[arg-type]
    return path, len(best.vertices)


def _child(path: str, backend: str, cpu: bool, preview: bool = True) -> None:
    """Run the pipeline once on ``path`` and print one JSON line of measurements."""
    if backend == "fallback":
        sys.modules["embreex"] = None  # type: ignore[assignment]  # import embreex now fails
    import trimesh

    from autoragdoll.pipeline import geometry, samples
    from autoragdoll.pipeline.options import PipelineOptions
    from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
    from autoragdoll.pipeline.timing import StageTimer
    from bench.common import peak_rss_mb

    if cpu:
        StageTimer.clock = time.process_time  # type: ignore[method-assign]
    tiny = samples.make("humanoid", segments=6).mesh.export(file_type="glb")
    opts = PipelineOptions(physics_preview=preview)
    run_pipeline(MeshSource(tiny, "glb"), opts)  # imports and first calls
    data = Path(path).read_bytes()
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_pipeline(MeshSource(data, "glb"), opts)
    wall, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    peak_mb = peak_rss_mb()
    load = float("inf")
    clock = time.process_time if cpu else time.perf_counter
    for _ in range(3):
        t = clock()
        trimesh.load(path, force="mesh", process=False)
        load = min(load, clock() - t)
    print(json.dumps({
        "backend": "embree" if geometry.embree_available() else "fallback",
        "vertices": len(res.mesh.vertices), "stages": res.timings["stages"],
        "total": res.timings["total"], "wall": wall, "cpu": cpu_s, "peak_mb": peak_mb, "load": load,
    }))


def _run_child(path: Path, backend: str, cpu: bool, preview: bool = True) -> dict[str, object]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "bench.bench_pipeline", "--child", str(path), backend,
           *(["--cpu"] if cpu else []), *([] if preview else ["--no-preview"])]
    if hasattr(os, "sched_getaffinity"):
        core = min(os.sched_getaffinity(0))
        cmd = ["taskset", "-c", str(core), *cmd] if _has_taskset() else cmd
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"child failed ({backend}, {path.name}):\n{out.stderr[-2000:]}")
    row: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    if row["backend"] != backend:
        raise SystemExit(f"asked for {backend} but the child ran {row['backend']}")
    return row


def _has_taskset() -> bool:
    from shutil import which

    return which("taskset") is not None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)),
                    help="comma-separated target vertex counts")
    ap.add_argument("--backends", default=",".join(BACKENDS), help="embree,fallback")
    ap.add_argument("--figure", default="humanoid")
    ap.add_argument("--model", type=Path, help="a real mesh and its subdivisions instead")
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    ap.add_argument("--cpu", action="store_true",
                    help="time stages in process CPU seconds (a machine shared with other work)")
    ap.add_argument("--no-preview", action="store_true",
                    help="run with physics_preview off (its column stays 0)")
    ap.add_argument("--child", nargs=2, metavar=("GLB", "BACKEND"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(*args.child, cpu=args.cpu, preview=not args.no_preview)
        return
    from autoragdoll.pipeline.orchestrator import STAGES

    cols = list(STAGES)
    short = {c: c.replace("mesh_loading", "load").replace("decomposition", "decomp")
             .replace("triangulation", "triang").replace("chordal_axis", "axis")
             .replace("refinement", "refine").replace("projection", "project")
             .replace("silhouette", "silhou") for c in cols}
    head = (f"{'target':>7s} {'backend':>8s} {'verts':>7s} "
            + " ".join(f"{short[c]:>8s}" for c in cols)
            + f" {'total':>7s} {'peakMB':>7s} {'us/vert':>8s} {'trimesh':>8s} {'ratio':>6s}")
    print(head, flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            path, _ = (_subdivided(args.model, size, Path(tmp)) if args.model
                       else _make_mesh(size, args.figure, Path(tmp)))
            for backend in args.backends.split(","):
                row = _run_child(path, backend, args.cpu, preview=not args.no_preview)
                st: dict[str, float] = row["stages"]  # type: ignore[assignment]
                n, total = int(row["vertices"]), float(row["total"])  # type: ignore[arg-type]
                load = float(row["load"])  # type: ignore[arg-type]
                print(f"{size:7d} {backend:>8s} {n:7d} "
                      + " ".join(f"{st.get(c, 0.0):8.3f}" for c in cols)
                      + f" {total:7.3f} {float(row['peak_mb']):7.0f} {1e6 * total / n:8.2f}"  # type: ignore[arg-type]
                      f" {load:8.4f} {total / load:6.0f}", flush=True)
                rows.append({"target": size, **row})
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
