"""/healthz (the process is up) and /readyz (broker, job store and storage reachable and
writable; under ``serve``, its worker process running)."""

from __future__ import annotations

from collections.abc import Callable

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from autoragdoll.service.api.deps import QueueDep, StorageDep, StoreDep
from autoragdoll.service.api.errors import ProblemError, problem_responses
from autoragdoll.service.api.schemas import Health
from autoragdoll.service.problems import problem

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="Liveness")
def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", response_model=Health, responses=problem_responses(503),
            summary="Readiness: broker, job store and storage reachable and writable, and "
                    "(under `serve`) its worker running")
async def readyz(request: Request, store: StoreDep, storage: StorageDep, queue: QueueDep
                 ) -> Health:
    checks: dict[str, str] = {}
    probes: dict[str, Callable[[], None]] = {
        "store": store.ping, "storage": storage.ping, "broker": queue.ping}
    worker_check = getattr(request.app.state, "worker_check", None)
    if worker_check is not None:
        probes["worker"] = worker_check
    for name, probe in probes.items():
        try:
            await run_in_threadpool(probe)
            checks[name] = "ok"
        except Exception as exc:  # any failure means not ready
            checks[name] = f"{type(exc).__name__}: {exc}"
    if any(v != "ok" for v in checks.values()):
        raise ProblemError(problem("not-ready", "a dependency is unreachable", checks=checks),
                           {"Retry-After": "5"})
    return Health(status="ready", checks=checks)
