"""Decomposition cost from 1k to 300k vertices: the report's score with a k-d tree.

Run: ``python -m bench.bench_decomposition``. Times the decomposition stage alone (the
curve skeleton comes from a full run) and prints microseconds per vertex, which stays flat
when cost grows linearly. The 2014 report's all-pairs version took 3.3 s at 17k vertices.
"""

from __future__ import annotations

import time

from autoragdoll.pipeline import decomposition, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline


def main() -> None:
    print(f"{'vertices':>9s} {'seconds':>9s} {'us/vertex':>10s}")
    for seg in (10, 24, 48, 96, 140, 200):
        mesh = samples.to_mesh(samples.make("humanoid", segments=seg))
        curve = run_pipeline(mesh, PipelineOptions()).curve
        t0 = time.perf_counter()
        decomposition.run(mesh, curve)
        dt = time.perf_counter() - t0
        print(f"{len(mesh.vertices):9d} {dt:9.3f} {1e6 * dt / len(mesh.vertices):10.2f}")


if __name__ == "__main__":
    main()
