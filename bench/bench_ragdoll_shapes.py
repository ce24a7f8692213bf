"""Ragdoll coverage and overlap for every body shape on every model.

Run from the repository root: ``python -m bench.bench_ragdoll_shapes [--models a.obj b.off]``.
Each mesh (the procedural figures, then every mesh in ../shared/models) runs the pipeline
once; the ragdoll stage then runs again for each shape on that run's skeleton. Prints, per
model and shape, the share of rigged vertices inside a body grown by 5% (coverage), the
worst non-adjacent overlap (intersection / smaller volume) and the body count, then each
shape's worst and mean coverage. The default shape is the one that keeps every model at
>= 95% coverage and also passes every physics check (tests/pipeline/test_rig_models.py):
on 2026-12-14 capsule (worst 0.952) did both; box had the best worst case (0.965) but, as the
default, failed 11 MuJoCo/Bullet rest and drop checks.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from autoragdoll.pipeline import ragdoll, samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.pipeline.results import Mesh, Skeleton
from tests.pipeline.model_runs import model_options

SHARED_MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"
SIDECAR_SUFFIXES = (".tgf", "_rig.txt", ".md")
SHAPES = ("capsule", "ellipsoid", "box")


def cases(names: list[str] | None) -> list[tuple[str, Mesh, Skeleton]]:
    """(name, mesh, skeleton) of each figure and shared model, from one pipeline run each."""
    out = []
    for fig in samples.NAMES:
        if names is None or f"sample:{fig}" in names:
            res = run_pipeline(samples.to_mesh(samples.make(fig)))
            out.append((f"sample:{fig}", res.mesh, res.skeleton))
    files = sorted(SHARED_MODELS.iterdir()) if SHARED_MODELS.is_dir() else []
    for path in files:
        if path.name.endswith(SIDECAR_SUFFIXES) or (names is not None and path.name not in names):
            continue
        res = run_pipeline(MeshSource(path.read_bytes(), path.suffix.lstrip(".")),
                           model_options(path.name))
        out.append((path.name, res.mesh, res.skeleton))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--models", nargs="*", default=None)
    args = ap.parse_args()
    table: dict[str, list[float]] = {s: [] for s in SHAPES}
    print(f"{'model':24s} " + " ".join(f"{s + ' cov/ovl/n':>22s}" for s in SHAPES))
    for name, mesh, skel in cases(args.models):
        cells = []
        for shape in SHAPES:
            doll = ragdoll.run(mesh, skel, options=PipelineOptions(shape=shape))
            d = doll.diagnostics
            table[shape].append(float(d["coverage"]))
            cells.append(f"{d['coverage']:.3f}/{d['max_overlap_nonadjacent']:.3f}/{d['bodies']:3d}")
        print(f"{name:24s} " + " ".join(f"{c:>22s}" for c in cells), flush=True)
    for shape, cov in table.items():
        if cov:
            below = sum(c < 0.95 for c in cov)
            print(f"{shape:10s} worst {min(cov):.3f} mean {sum(cov) / len(cov):.3f} "
                  f"below 0.95: {below} of {len(cov)}")


if __name__ == "__main__":
    main()
