"""One row per real model: size, skeleton, spine, containment and stage times.

Run: ``python -m bench.bench_models`` (needs ../shared/models). ``spine`` is the geometric
check used by the tests: one tree edge separates the two lowest leaves (legs) from the
highest leaf (head) and the other upper leaves (arms).
"""

from __future__ import annotations

from pathlib import Path

from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from tests.pipeline.model_runs import model_options
from tests.pipeline.skeleton_checks import has_spine, leaves

MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"
SIDECARS = (".tgf", "_rig.txt", ".md")


def main() -> None:
    print(f"{'model':22s} {'verts':>7s} {'closed':>6s} {'joints':>6s} {'leaves':>6s} "
          f"{'biped':>5s} {'spine':>5s} {'inside':>6s} {'decomp s':>8s} {'total s':>7s}")
    for path in sorted(MODELS.iterdir()):
        if path.name.endswith(SIDECARS):
            continue
        res = run_pipeline(MeshSource(path.read_bytes(), path.suffix[1:]), model_options(path.name))
        sk = res.skeleton
        print(f"{path.name:22s} {len(res.mesh.vertices):7d} {str(res.mesh.watertight):>6s} "
              f"{len(sk.names):6d} {len(leaves(sk)):6d} "
              f"{str(res.axis.diagnostics['humanoid']):>5s} {str(has_spine(sk)):>5s} "
              f"{sk.diagnostics['joints_inside']:6.2f} "
              f"{res.timings['stages']['decomposition']:8.3f} {res.timings['total']:7.2f}")


if __name__ == "__main__":
    main()
