"""Time the outline stages (projection, silhouette contour/alpha, triangulation) by size.

Run from the repository root: ``python -m bench.bench_outline [--repeat N] [--figure NAME]``.
Prints one row per mesh size with the best-of-N wall time of each stage in seconds and
the IoU of the alpha-shape outline against the exact contour outline.
"""

from __future__ import annotations

import argparse

from autoragdoll.pipeline import projection, samples, silhouette, triangulation
from autoragdoll.pipeline.options import PipelineOptions
from bench.common import best_of

# samples.make segments giving about 1k, 10k, 50k and 200k vertices for the humanoid.
SEGMENTS = (10, 36, 84, 162)


def bench_row(figure: str, segments: int, repeat: int) -> dict[str, float]:
    """Stage times and alpha-vs-contour IoU for one figure resolution."""
    mesh = samples.to_mesh(samples.make(figure, segments=segments))
    contour, alpha = PipelineOptions(), PipelineOptions(silhouette="alpha")
    t_proj, proj = best_of(lambda: projection.run(mesh, options=contour), repeat)
    t_cont, sil = best_of(lambda: silhouette.run(mesh, proj, options=contour), repeat)
    t_alpha, sil_a = best_of(lambda: silhouette.run(mesh, proj, options=alpha), repeat)
    t_tri, _ = best_of(lambda: triangulation.run(sil, options=contour), repeat)
    iou = sil.geometry.intersection(sil_a.geometry).area / sil.geometry.union(sil_a.geometry).area
    return {"vertices": len(mesh.vertices), "projection": t_proj, "contour": t_cont,
            "alpha": t_alpha, "triangulation": t_tri, "iou": iou}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--figure", default="humanoid", choices=samples.NAMES)
    args = parser.parse_args()
    cols = ("vertices", "projection", "contour", "alpha", "triangulation", "iou")
    print(" | ".join(f"{c:>13s}" for c in cols))
    for seg in SEGMENTS:
        row = bench_row(args.figure, seg, args.repeat)
        print(" | ".join(f"{row[c]:>13d}" if c == "vertices" else f"{row[c]:>13.4f}"
                         for c in cols), flush=True)


if __name__ == "__main__":
    main()
