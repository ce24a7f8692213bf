"""Every error answer is application/problem+json; handlers are installed once per app."""

from __future__ import annotations

import logging
import secrets
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path

from autoragdoll.pipeline.errors import PipelineError
from autoragdoll.service.api.schemas import Problem
from autoragdoll.service.problems import (
    INTERNAL_DETAIL,
    PROBLEM_MEDIA_TYPE,
    error_record,
    is_disk_full,
    problem,
)
from autoragdoll.service.storage import StorageUnavailable
from autoragdoll.service.validation import InvalidUpload

log = logging.getLogger(__name__)
# Random bytes of the reference an internal error's answer and its log line share.
REFERENCE_BYTES = 6
_HTTP_CODES = {404: "not-found", 405: "method-not-allowed", 413: "content-too-large",
               503: "not-ready"}
# OpenAPI description of the problem answers a route may give.
PROBLEM_CONTENT = {PROBLEM_MEDIA_TYPE: {"schema": Problem.model_json_schema()}}


class ProblemError(Exception):
    """Raise to answer with ``document`` (a problem dict) and optional extra headers."""

    def __init__(self, document: dict[str, Any], headers: dict[str, str] | None = None) -> None:
        super().__init__(document.get("detail", ""))
        self.document = document
        self.headers = headers or {}


def problem_response(document: dict[str, Any], headers: dict[str, str] | None = None
                     ) -> JSONResponse:
    return JSONResponse(jsonable_encoder(document), status_code=int(document["status"]),
                        media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entry documenting problem answers with these statuses."""
    return {s: {"description": "Problem details (RFC 9457)", "content": PROBLEM_CONTENT}
            for s in statuses}


def allowed_methods(request: Request) -> list[str]:
    """Every method the API serves at the request's path, from its OpenAPI document (one
    path can have several routes, e.g. GET and DELETE /v1/jobs/{id}, and the router's own
    405 names only the first's)."""
    table = getattr(request.app.state, "allowed_methods", None)
    if table is None:
        table = []
        for path, operations in request.app.openapi()["paths"].items():
            methods = {m.upper() for m in operations}
            if "GET" in methods:
                methods.add("HEAD")
            table.append((compile_path(path)[0], sorted(methods)))
        request.app.state.allowed_methods = table
    for regex, methods in table:
        if regex.match(request.url.path):
            return list(methods)
    return []


def install(app: FastAPI) -> None:
    """Register the problem+json handlers on ``app``."""

    @app.exception_handler(ProblemError)
    async def _problem(_: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(exc.document, exc.headers)

    @app.exception_handler(PipelineError)
    async def _pipeline(_: Request, exc: PipelineError) -> JSONResponse:
        return problem_response(error_record(exc))

    @app.exception_handler(InvalidUpload)
    async def _invalid(_: Request, exc: InvalidUpload) -> JSONResponse:
        extra: dict[str, Any] = {"errors": exc.errors} if exc.errors else {}
        return problem_response(problem(exc.code, exc.detail, **extra))

    @app.exception_handler(StorageUnavailable)
    async def _storage(_: Request, exc: StorageUnavailable) -> JSONResponse:
        log.warning("artifact store unavailable: %s", exc)
        return problem_response(problem("storage-unavailable", str(exc)), {"Retry-After": "5"})

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
                  for e in exc.errors()]
        return problem_response(problem("invalid-request", "request parameters are invalid",
                                        errors=errors))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "http-error")
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = ", ".join(allowed_methods(request))
        return problem_response(problem(code, str(exc.detail), status=exc.status_code), headers)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        if is_disk_full(exc):
            log.error("disk full: %s", exc)
            return problem_response(problem("insufficient-storage", "the server's disk is full"),
                                    {"Retry-After": "5"})
        reference = secrets.token_hex(REFERENCE_BYTES)
        log.error("unhandled error in %s %s (reference %s)", request.method, request.url.path,
                  reference, exc_info=exc, extra={"reference": reference})
        return problem_response(problem("internal-error", f"{INTERNAL_DETAIL} (reference {reference})",
                                        reference=reference))
