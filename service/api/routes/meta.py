"""/v1/schemas/pipeline-options: the JSON Schema of the ``options`` a job takes (the
dashboard builds its options form from it)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from autoragdoll.pipeline.options import PipelineOptions

router = APIRouter(tags=["schemas"])


@router.get("/v1/schemas/pipeline-options", summary="JSON Schema of the pipeline options",
            response_model=dict[str, Any])
def pipeline_options_schema() -> dict[str, Any]:
    return PipelineOptions.model_json_schema()
