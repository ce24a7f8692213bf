"""Time the rigging stages (skinning, ragdoll, GLB export) by mesh size.

Run from the repository root: ``python -m bench.bench_rig [--repeat N] [--figure NAME]``.
Inputs are the procedural figures with their ground-truth skeleton. Prints one row per
size with the best-of-N wall time of each stage in seconds, plus the GLB size in MB.

To add a stage, append a :class:`Stage` to ``STAGES``: its ``run`` takes the
:class:`Inputs` and the results of the stages before it (by name) and returns its own.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from autoragdoll.pipeline import ragdoll, samples, skinning
from autoragdoll.pipeline.export import gltf
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.results import Mesh, Skeleton
from bench.common import best_of

# samples.make segments giving about 1k, 10k, 50k and 200k vertices for the humanoid.
SEGMENTS = (10, 36, 84, 162)


@dataclass(frozen=True, slots=True)
class Inputs:
    """One benchmark case: a figure's mesh, its true skeleton and the options."""

    mesh: Mesh
    skel: Skeleton
    options: PipelineOptions


@dataclass(frozen=True, slots=True)
class Stage:
    """A timed stage: ``run(inputs, earlier_results) -> result``."""

    name: str
    run: Callable[[Inputs, dict[str, Any]], Any]


STAGES: list[Stage] = [
    Stage("skinning", lambda x, _: skinning.run(x.mesh, x.skel, options=x.options)),
    Stage("ragdoll", lambda x, _: ragdoll.run(x.mesh, x.skel, options=x.options)),
    Stage("export", lambda x, r: gltf.export_glb(
        x.mesh, x.skel, r["skinning"], r["ragdoll"], options=x.options)),
]


def bench_row(figure: str, segments: int, repeat: int) -> dict[str, float]:
    """Stage times for one figure resolution."""
    sample = samples.make(figure, segments=segments)
    inputs = Inputs(samples.to_mesh(sample), samples.true_skeleton(sample), PipelineOptions())
    row: dict[str, float] = {"vertices": float(len(inputs.mesh.vertices))}
    results: dict[str, Any] = {}
    for stage in STAGES:
        row[stage.name], results[stage.name] = best_of(
            lambda s=stage: s.run(inputs, results), repeat)
    if isinstance(results.get("export"), bytes):
        row["glb_mb"] = len(results["export"]) / 1e6
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--figure", default="humanoid", choices=samples.NAMES)
    parser.add_argument("--segments", type=int, nargs="*", default=list(SEGMENTS))
    args = parser.parse_args()
    rows = [bench_row(args.figure, s, args.repeat) for s in args.segments]
    cols = list(rows[0])
    print(" ".join(f"{c:>10}" for c in cols))
    for row in rows:
        print(" ".join(f"{int(row[c]):>10d}" if c == "vertices" else f"{row[c]:>10.3f}"
                       for c in cols))


if __name__ == "__main__":
    main()
