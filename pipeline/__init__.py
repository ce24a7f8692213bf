"""autoragdoll geometry pipeline: mesh in, skeleton, skin and ragdoll out.

Importable with no web or queue dependency. The public entry point is
:func:`autoragdoll.pipeline.orchestrator.run_pipeline`.
"""

from autoragdoll.pipeline.errors import PipelineError
from autoragdoll.pipeline.options import PipelineOptions

__all__ = ["PipelineError", "PipelineOptions", "run_pipeline"]


def __getattr__(name: str) -> object:
    if name == "run_pipeline":
        from autoragdoll.pipeline.orchestrator import run_pipeline

        return run_pipeline
    raise AttributeError(name)
