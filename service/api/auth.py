"""Who is calling, and may they: Bearer API keys, open mode, the per-key request rate and the
admission limits of a submission, as ASGI middleware that answers before any body is read.

Every ``/v1/`` request needs ``Authorization: Bearer KEY`` once a key exists. With no active
key the service is in open mode (one anonymous caller who sees everything), which the app
allows only on a loopback bind (see :func:`open_mode_allowed`).
"""

from __future__ import annotations

import ipaddress
import json
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import anyio
from starlette.types import ASGIApp, Receive, Scope, Send

from autoragdoll.service.jobstore import QUEUED, UNFINISHED, Caps, JobRecord, JobStore, OverCap
from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem
from autoragdoll.service.settings import Settings
from autoragdoll.service.tenants import OPEN_TENANT, AccessStore, ApiKey, secret_matches, split_key

PROTECTED_PREFIX = "/v1/"
SUBMIT_PATH = "/v1/jobs"
KEY_CACHE_S = 1.0  # a created or revoked key takes effect within this long
IDEMPOTENCY_HEADER = b"idempotency-key"


@dataclass(frozen=True, slots=True)
class Principal:
    """The caller: its tenant, the id of its key ("" in open mode), and whether it is admin."""

    tenant: str
    key_id: str
    admin: bool
    client: str = ""

    def sees(self, job: JobRecord) -> bool:
        """True when the job is this caller's (or the caller is admin)."""
        return self.admin or job.tenant == self.tenant


def open_principal(client: str) -> Principal:
    return Principal(tenant=OPEN_TENANT, key_id="", admin=True, client=client)


def is_loopback(host: str) -> bool:
    """True for a bind address only this machine can reach."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def open_mode_allowed(settings: Settings) -> bool:
    """Open mode (no keys) is allowed on a loopback bind unless keys are required."""
    return is_loopback(settings.host) and not settings.require_keys


def refuse_unprotected_start(settings: Settings, access: AccessStore) -> None:
    """Raise when the service would listen beyond loopback with no key to protect it."""
    if open_mode_allowed(settings) or access.has_active_keys():
        return
    why = ("binds to a non-loopback address" if not is_loopback(settings.host)
           else "has AUTORAGDOLL_REQUIRE_KEYS set")
    raise SystemExit(
        f"autoragdoll: refusing to start: the service {why} ({settings.host}) and no API key "
        "exists, so anyone who can reach it could read and delete every job. Create one first: "
        "`autoragdoll keys create --tenant NAME` (add --admin for a key that sees all tenants), "
        "or bind to 127.0.0.1 for open local use.")


class KeyCache:
    """Key records and the open-mode flag, cached for ``KEY_CACHE_S`` seconds."""

    def __init__(self, access: AccessStore) -> None:
        self.access = access
        self._keys: dict[str, tuple[float, ApiKey | None]] = {}
        self._any: tuple[float, bool] = (-math.inf, False)
        self._lock = threading.Lock()

    def key(self, key_id: str, now: float) -> ApiKey | None:
        with self._lock:
            hit = self._keys.get(key_id)
        if hit is not None and now - hit[0] < KEY_CACHE_S:
            return hit[1]
        record = self.access.get_key(key_id)
        with self._lock:
            if len(self._keys) > 10_000:
                self._keys.clear()
            self._keys[key_id] = (now, record)
        return record

    def any_active(self, now: float) -> bool:
        if now - self._any[0] >= KEY_CACHE_S:
            self._any = (now, self.access.has_active_keys())
        return self._any[1]


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return value.decode("latin-1")
    return None


def reached_on_loopback(scope: Scope) -> bool:
    """False when the request came in on a non-loopback address, whatever the settings say
    (``uvicorn --host 0.0.0.0`` launched by hand): open mode never serves such a request.
    A unix socket or an in-process test client (no IP address) counts as local."""
    server = scope.get("server")
    if not server:
        return True
    try:
        ipaddress.ip_address(str(server[0]).strip("[]"))
    except ValueError:
        return True
    return is_loopback(str(server[0]))


def client_address(scope: Scope) -> str:
    client = scope.get("client")
    return f"{client[0]}:{client[1]}" if client else ""


class AccessMiddleware:
    """Authenticate every ``/v1/`` request, spend one token of its key's rate bucket, and
    refuse a submission when its tenant or the whole queue is full; the caller ends up in
    ``scope["state"]["principal"]``."""

    def __init__(self, app: ASGIApp, *, settings: Settings, access: AccessStore,
                 store: JobStore) -> None:
        self.app, self.settings, self.access, self.store = app, settings, access, store
        self.keys = KeyCache(access)
        self.open_allowed = open_mode_allowed(settings)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith(PROTECTED_PREFIX):
            await self.app(scope, receive, send)
            return
        try:
            verdict = await anyio.to_thread.run_sync(self._admit, scope)
        except Exception as exc:  # the store is unreachable: say so, do not guess
            doc = problem("store-unavailable", f"the key store is unreachable ({type(exc).__name__})")
            await _answer(send, doc, {"Retry-After": str(self.settings.retry_after_s)})
            return
        if isinstance(verdict, Principal):
            scope.setdefault("state", {})["principal"] = verdict
            await self.app(scope, receive, send)
            return
        await _answer(send, *verdict)

    def _admit(self, scope: Scope) -> Principal | tuple[dict[str, Any], dict[str, str]]:
        now = time.time()
        principal = self._authenticate(scope, now)
        if not isinstance(principal, Principal):
            return principal
        bucket = principal.key_id or "client:" + principal.client.rpartition(":")[0]
        wait = self.access.take_token(bucket, self.settings.rate_limit_per_s,
                                      self.settings.rate_limit_burst, now)
        if wait > 0:
            return (problem("rate-limited", f"more than {self.settings.rate_limit_per_s:g} "
                            f"requests per second (burst {self.settings.rate_limit_burst}) "
                            "with this key", retry_after_s=math.ceil(wait)),
                    {"Retry-After": str(max(1, math.ceil(wait)))})
        if scope["method"] == "POST" and scope["path"].rstrip("/") == SUBMIT_PATH:
            refusal = admission(self.settings, self.store, self.access, principal,
                                _header(scope, IDEMPOTENCY_HEADER))
            if refusal is not None:
                return refusal
        return principal

    def _authenticate(self, scope: Scope, now: float
                      ) -> Principal | tuple[dict[str, Any], dict[str, str]]:
        client = client_address(scope)
        header = _header(scope, b"authorization")
        if (header is None and self.open_allowed and reached_on_loopback(scope)
                and not self.keys.any_active(now)):
            return open_principal(client)
        scheme, _, token = (header or "").partition(" ")
        parts = split_key(token.strip()) if scheme.lower() == "bearer" else None
        key = self.keys.key(parts[0], now) if parts else None
        if parts is None or key is None or not key.active or not secret_matches(key, parts[1]):
            why = ("send Authorization: Bearer <API key>" if header is None
                   else "the API key is malformed, unknown or revoked")
            if header is None and self.open_allowed and not reached_on_loopback(scope):
                why += (" (without keys this service answers only on loopback; create one with "
                        "`autoragdoll keys create --tenant NAME`)")
            return (problem("unauthorized", why),
                    {"WWW-Authenticate": 'Bearer realm="autoragdoll"'})
        return Principal(tenant=key.tenant, key_id=key.id, admin=key.admin, client=client)


def admission(settings: Settings, store: JobStore, access: AccessStore, principal: Principal,
              idempotency_key: str | None) -> tuple[dict[str, Any], dict[str, str]] | None:
    """Why a new job of ``principal`` may not be queued now (problem, headers), or None.

    A retry whose Idempotency-Key is already recorded is let through: it creates nothing."""
    if idempotency_key and access.peek_idempotency(principal.tenant, idempotency_key):
        return None
    active = store.count(UNFINISHED, tenant=principal.tenant)
    if active >= settings.max_active_jobs_per_tenant:
        return over_cap(settings, OverCap("tenant", active, settings.max_active_jobs_per_tenant))
    depth = store.count({QUEUED})
    if depth >= settings.max_queue_depth:
        return over_cap(settings, OverCap("queue", depth, settings.max_queue_depth))
    return None


def caps(settings: Settings) -> Caps:
    """The admission limits the store enforces atomically when it creates a job."""
    return Caps(tenant_active=settings.max_active_jobs_per_tenant, queued=settings.max_queue_depth)


def over_cap(settings: Settings, exc: OverCap) -> tuple[dict[str, Any], dict[str, str]]:
    """The 429 (tenant) or 503 (whole queue) answer to a full queue."""
    retry = {"Retry-After": str(settings.limit_retry_after_s)}
    if exc.which == "tenant":
        return (problem("too-many-active-jobs", f"tenant has {exc.count} queued or running "
                        f"jobs; the limit is {exc.limit}"), retry)
    return (problem("queue-full", f"{exc.count} jobs are queued; the limit is {exc.limit}"), retry)


async def _answer(send: Send, document: dict[str, Any], headers: dict[str, str]) -> None:
    body = json.dumps(document).encode()
    raw = [(b"content-type", PROBLEM_MEDIA_TYPE.encode()),
           (b"content-length", str(len(body)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in headers.items()]
    await send({"type": "http.response.start", "status": int(document["status"]), "headers": raw})
    await send({"type": "http.response.body", "body": body})
