"""Job webhooks: who to call when a job ends, the signed request (Standard Webhooks), and one
delivery attempt, with SSRF protection. The retrying Celery task is in
:mod:`autoragdoll.worker.tasks`. Imports neither FastAPI nor Celery.

A job is announced to its own ``callback_url`` and to its tenant's webhook URL (once when
they are the same), on ``succeeded``, ``failed`` and ``canceled``. The body is
``{"type": "job.<status>", "timestamp": ..., "data": <the job as GET /v1/jobs/{id} shows it>}``,
signed with the tenant's secret; ``webhook-id`` stays the same across retries.
"""

from __future__ import annotations

import ipaddress
import json
import socket
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any
from urllib.parse import urlsplit

import httpx
from standardwebhooks.webhooks import Webhook

from autoragdoll.service.api.schemas import job_public
from autoragdoll.service.jobstore import FINAL, JobRecord, JobStore
from autoragdoll.service.settings import Settings
from autoragdoll.service.tenants import AccessStore

MAX_URL_CHARS = 2048
MAX_ERROR_CHARS = 300
USER_AGENT = "autoragdoll-webhooks/1"
SCHEMES = ("http", "https")
DEFAULT_PORTS = {"http": 80, "https": 443}

IpAddress = ipaddress.IPv4Address | ipaddress.IPv6Address


class UnsafeTarget(ValueError):
    """A webhook URL that is malformed or points where the service may not call."""


def _forbidden(ip: IpAddress) -> bool:
    """True for private, loopback, link-local, multicast, reserved or unspecified addresses."""
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return (ip.is_private or ip.is_loopback or ip.is_link_local or ip.is_multicast
            or ip.is_reserved or ip.is_unspecified)


def check_url(url: str, *, allow_private: bool) -> str:
    """``url`` when it is an absolute http(s) URL whose host is not a refused literal address
    (names are resolved, and checked again, at delivery); UnsafeTarget otherwise."""
    if len(url) > MAX_URL_CHARS:
        raise UnsafeTarget(f"callback URL longer than {MAX_URL_CHARS} characters")
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise UnsafeTarget(f"callback URL is malformed: {exc}") from exc
    if parts.scheme not in SCHEMES or not parts.hostname:
        raise UnsafeTarget("callback URL must be an absolute http:// or https:// URL")
    if port == 0:
        raise UnsafeTarget("callback URL has port 0")
    if any(c.isspace() or ord(c) < 32 for c in url):
        raise UnsafeTarget("callback URL contains whitespace or control characters")
    host = parts.hostname
    if not allow_private:
        if host == "localhost" or host.endswith(".localhost"):
            raise UnsafeTarget("callback URL points at this machine (localhost)")
        try:
            literal = ipaddress.ip_address(host)
        except ValueError:
            literal = None
        if literal is not None and _forbidden(literal):
            raise UnsafeTarget(f"callback URL points at a private, loopback or link-local "
                               f"address ({literal})")
    return url


def resolve(url: str, *, allow_private: bool) -> str:
    """The address to connect to for ``url``: every address its host resolves to must be
    allowed (so a name cannot smuggle in an internal address); UnsafeTarget otherwise."""
    parts = urlsplit(check_url(url, allow_private=allow_private))
    host = parts.hostname or ""
    port = parts.port or DEFAULT_PORTS[parts.scheme]
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError) as exc:
        raise UnsafeTarget(f"cannot resolve {host!r}: {exc}") from exc
    addresses = [ipaddress.ip_address(info[4][0]) for info in infos]
    refused = [a for a in addresses if _forbidden(a)]
    if refused and not allow_private:
        raise UnsafeTarget(f"{host!r} resolves to a private, loopback or link-local address "
                           f"({refused[0]})")
    if not addresses:
        raise UnsafeTarget(f"{host!r} has no address")
    return str(addresses[0])


def event_type(job: JobRecord) -> str:
    return f"job.{job.status}"


def message_id(job: JobRecord) -> str:
    """``webhook-id``: one per job and final state, the same on every retry."""
    return f"msg_{job.id}_{job.status}"


def payload(job: JobRecord, now: float) -> bytes:
    """The JSON body announcing the job's final state."""
    body = {"type": event_type(job),
            "timestamp": datetime.fromtimestamp(now, tz=UTC).isoformat(),
            "data": job_public(job).model_dump(mode="json")}
    return json.dumps(body, separators=(",", ":")).encode()


def signed_headers(secret: str, msg_id: str, now: float, body: bytes) -> dict[str, str]:
    """The three Standard Webhooks headers for ``body``."""
    stamp = datetime.fromtimestamp(int(now), tz=UTC)
    return {"webhook-id": msg_id, "webhook-timestamp": str(int(now)),
            "webhook-signature": Webhook(secret).sign(msg_id, stamp, body),
            "content-type": "application/json", "user-agent": USER_AGENT}


def targets(job: JobRecord, tenant_url: str | None) -> list[str]:
    """Where the job is announced: its callback URL, then its tenant's (deduplicated)."""
    out: list[str] = []
    for url in (job.callback_url, tenant_url):
        if url and url not in out:
            out.append(url)
    return out


def has_targets(job: JobRecord, access: AccessStore) -> bool:
    tenant = access.tenant(job.tenant) if job.tenant else None
    return bool(targets(job, tenant.webhook_url if tenant else None))


def post(url: str, body: bytes, headers: dict[str, str], *, settings: Settings
         ) -> tuple[int | None, str | None]:
    """One POST to ``url`` pinned to its checked address; (HTTP status, error text)."""
    try:
        address = resolve(url, allow_private=settings.webhook_allow_private)
    except UnsafeTarget as exc:
        return None, f"refused: {exc}"
    parts = urlsplit(url)
    target = httpx.URL(url).copy_with(host=address)
    host_header = parts.netloc.rpartition("@")[2]
    extensions = {"sni_hostname": parts.hostname} if parts.scheme == "https" else {}
    try:
        with httpx.Client(timeout=settings.webhook_timeout_s, follow_redirects=False) as client, \
                client.stream("POST", target, content=body, extensions=extensions,
                              headers={**headers, "host": host_header}) as r:
            code = r.status_code  # the answer's body is never read: a receiver cannot stall us
    except httpx.HTTPError as exc:
        return None, f"{type(exc).__name__}: {exc}"[:MAX_ERROR_CHARS]
    if 200 <= code < 300:
        return code, None
    return code, f"receiver answered {code}"


def deliver_pending(job_id: str, attempt: int, *, store: JobStore, access: AccessStore,
                    settings: Settings, now: Callable[[], float] = time.time) -> list[str]:
    """Try every target of the job's final state that has no successful delivery yet, record
    each attempt on the job; returns the targets that still failed."""
    job = store.get(job_id)
    if job is None or job.status not in FINAL:
        return []
    tenant = access.tenant(job.tenant) if job.tenant else None
    event = event_type(job)
    done = {d["url"] for d in job.webhooks or [] if d.get("delivered") and d.get("event") == event}
    pending = [u for u in targets(job, tenant.webhook_url if tenant else None) if u not in done]
    if not pending:
        return []
    if tenant is None:  # a job of open mode (no tenant): sign with a secret of its own
        tenant = access.ensure_tenant("open")
    failed = []
    for url in pending:
        moment = now()
        body = payload(job, moment)
        headers = signed_headers(tenant.webhook_secret, message_id(job), moment, body)
        status, error = post(url, body, headers, settings=settings)
        _record(store, job_id, {"url": url, "event": event, "attempt": attempt, "at": moment,
                                "status_code": status, "error": error, "delivered": error is None})
        if error is not None:
            failed.append(url)
    return failed


def _record(store: JobStore, job_id: str, attempt: dict[str, Any]) -> None:
    """Append one delivery attempt to the job (compare-and-set on its final state)."""
    for _ in range(5):
        job = store.get(job_id)
        if job is None or job.status not in FINAL:
            return
        changes = {"webhooks": [*(job.webhooks or []), attempt]}
        if store.update(job_id, expect={job.status}, changes=changes) is not None:
            return


def backoff_s(settings: Settings, retries: int) -> float:
    """Delay before retry number ``retries + 1``: the base doubled per earlier retry."""
    return settings.webhook_backoff_s * (2 ** retries)
