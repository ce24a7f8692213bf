"""Whole-pipeline stage timings from ~1k to ~200k vertices on the procedural humanoid.

Run from the repository root: ``python -m bench.bench_pipeline [--max-segments 200]``.
Prints one row per mesh size with every stage's seconds, and the growth exponent of the
total (log time / log vertices) between the smallest and the largest mesh.
"""

from __future__ import annotations

import argparse
import math
import time

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import STAGES, run_pipeline

SEGMENTS = (10, 24, 48, 96, 140, 200)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--max-segments", type=int, default=200)
    ap.add_argument("--figure", default="humanoid", choices=samples.NAMES)
    args = ap.parse_args()
    cols = list(STAGES)
    print("vertices " + " ".join(f"{c[:12]:>12s}" for c in cols) + "      total")
    rows: list[tuple[int, float]] = []
    for seg in (s for s in SEGMENTS if s <= args.max_segments):
        mesh = samples.to_mesh(samples.make(args.figure, segments=seg))
        t0 = time.perf_counter()
        res = run_pipeline(mesh, PipelineOptions())
        wall = time.perf_counter() - t0
        st = res.timings["stages"]
        n = len(mesh.vertices)
        rows.append((n, wall))
        print(f"{n:8d} " + " ".join(f"{st.get(c, 0.0):12.3f}" for c in cols) + f" {wall:10.3f}")
    if len(rows) >= 2:
        (n0, t0_), (n1, t1) = rows[0], rows[-1]
        print(f"growth exponent of total: {math.log(t1 / t0_) / math.log(n1 / n0):.2f}")


if __name__ == "__main__":
    main()
