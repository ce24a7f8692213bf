"""Compare the two lifting methods against the procedural figures' true bones.

Run: ``python -m bench.bench_lifting``. For every curve-skeleton point it measures the
distance to the nearest true bone segment (3D) and the error along the view direction
(depth), and reports mean / 95th percentile in centimetres, plus the joint-to-true-joint
distance of the final skeleton.
"""

from __future__ import annotations

import numpy as np

from autoragdoll.pipeline import samples
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import run_pipeline


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None] - a[None], ab) / (ab * ab).sum(1), 0, 1)
    return np.linalg.norm(p[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)


def main() -> None:
    print(f"{'figure':10s} {'lifting':18s} {'axis→bone cm':>14s} {'p95':>6s} {'|depth| cm':>11s}"
          f" {'joint→true cm':>14s}")
    for name in samples.NAMES:
        sample = samples.make(name)
        truth = samples.true_skeleton(sample)
        a = truth.positions[truth.parents[1:]]
        b = truth.positions[1:]
        for lifting in ("raycast", "second_projection"):
            res = run_pipeline(samples.to_mesh(sample), PipelineOptions(lifting=lifting))
            pts = np.concatenate(res.curve.branches)
            d3 = _segment_distance(pts, a, b).min(axis=1)
            # depth error: distance to the true bones measured along the view direction only
            view = res.projection.basis[2]
            flat = pts - np.outer(pts @ view, view)
            near = _segment_distance(flat, a - np.outer(a @ view, view),
                                     b - np.outer(b @ view, view)).argmin(axis=1)
            seg_a, seg_b = a[near], b[near]
            t = np.clip(np.einsum("nk,nk->n", pts - seg_a, seg_b - seg_a)
                        / np.einsum("nk,nk->n", seg_b - seg_a, seg_b - seg_a), 0, 1)
            closest = seg_a + t[:, None] * (seg_b - seg_a)
            depth = np.abs((pts - closest) @ view)
            jd = np.linalg.norm(res.skeleton.positions[:, None] - truth.positions[None], axis=2)
            print(f"{name:10s} {lifting:18s} {100 * d3.mean():14.2f} "
                  f"{100 * np.percentile(d3, 95):6.2f} {100 * depth.mean():11.2f} "
                  f"{100 * jd.min(axis=1).mean():14.2f}")


if __name__ == "__main__":
    main()
