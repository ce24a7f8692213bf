"""Ragdoll stage: one rigid body per skeleton segment, cone-twist joints between them.

Bodies are fitted to their segment's vertices in a PCA (or bone-aligned) frame
(:mod:`.fit`). A segment that is no rigid part of its own (too few points, swallowed by
another body, or so short that its parent and child bodies overlap) is merged into its
parent's body (:mod:`.merge`). Non-adjacent bodies are then shrunk away from each other,
cutting whichever of a pair uncovers fewer vertices, until they are separated, except that
two overlapping bodies whose separation would strip much of the mesh between them are
welded (a fixed constraint) instead (:mod:`.separate`). Masses and inertias follow from
shape volume and density (:mod:`.shapes`), damping from body size, friction from the
model's height and the bodies' radii (:mod:`.physics`), joint limits from the bodies'
geometry around each pivot (:mod:`.assemble`). The result is complete: the exports only
serialise it.
"""

from autoragdoll.pipeline.ragdoll.assemble import mesh_volume, run
from autoragdoll.pipeline.ragdoll.measure import (
    adjacent_pairs,
    body_level,
    body_volume,
    coverage,
    overlap_ratio,
    support_radius,
    swing_axes,
)
from autoragdoll.pipeline.ragdoll.physics import GRAVITY, damping
from autoragdoll.pipeline.ragdoll.shapes import SHAPES, Shape, shape_of

__all__ = [
    "GRAVITY",
    "SHAPES",
    "Shape",
    "adjacent_pairs",
    "body_level",
    "body_volume",
    "coverage",
    "damping",
    "mesh_volume",
    "overlap_ratio",
    "run",
    "shape_of",
    "support_radius",
    "swing_axes",
]
