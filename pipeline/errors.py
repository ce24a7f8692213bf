"""Typed pipeline errors. Each carries a stable ``code`` and the ``stage`` that raised it.

The service maps these once to RFC 9457 problem+json and HTTP statuses
(``autoragdoll.service.problems``), and the worker copies them into the job's failure record.
"""

from __future__ import annotations


class PipelineError(Exception):
    """Base of every error the pipeline raises on purpose."""

    code: str = "pipeline-error"
    title: str = "Pipeline error"

    def __init__(self, detail: str, *, stage: str = "unknown") -> None:
        super().__init__(detail)
        self.detail = detail
        self.stage = stage


class UnsupportedFormat(PipelineError):
    code = "unsupported-format"
    title = "Unsupported mesh format"


class UnreadableMesh(PipelineError):
    code = "unreadable-mesh"
    title = "Mesh could not be read"


class ExternalReference(PipelineError):
    code = "external-reference"
    title = "Mesh refers to an external resource"


class UnsupportedExtension(PipelineError):
    code = "unsupported-extension"
    title = "Mesh needs an unsupported extension"
    status = 415


class EmptyMesh(PipelineError):
    code = "empty-mesh"
    title = "Mesh has no usable geometry"


class InvalidGeometry(PipelineError):
    code = "invalid-geometry"
    title = "Mesh has invalid coordinates"


class MeshTooLarge(PipelineError):
    code = "mesh-too-large"
    title = "Mesh exceeds the configured size limit"


class DegenerateMesh(PipelineError):
    code = "degenerate-mesh"
    title = "Mesh is flat or encloses no volume"


class DegenerateSilhouette(PipelineError):
    code = "degenerate-silhouette"
    title = "Silhouette is degenerate"


class DegenerateSkeleton(PipelineError):
    code = "degenerate-skeleton"
    title = "No usable skeleton could be built"


class Canceled(PipelineError):
    """Raised by a progress callback to stop the run at a stage boundary."""

    code = "canceled"
    title = "Job canceled"



class RetargetFailed(PipelineError):
    code = "retarget-failed"
    title = "Animation could not be retargeted"
