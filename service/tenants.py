"""API keys, tenants, idempotency records and request-rate buckets, kept beside the jobs.

Keys look like ``ard_<key id>_<secret>``; only the SHA-256 of the secret is stored, so a key
is shown once, at creation. Each tenant has a Standard Webhooks signing secret (``whsec_``)
and an optional webhook URL. :class:`RedisAccessStore` uses the job store's Redis (keys under
``P:auth:``); :class:`SqliteAccessStore` adds tables to the embedded ``jobs.sqlite``.
Imports neither FastAPI nor Celery.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import re
import secrets
import sqlite3
import threading
import time
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import redis

from autoragdoll.service.jobstore import (
    RedisJobStore,
    SqliteJobStore,
    open_store,
    sqlite_connection,
    sqlite_transaction,
)
from autoragdoll.service.settings import Settings

KEY_PREFIX = "ard_"
KEY_ID_BYTES = 6
KEY_SECRET_BYTES = 32
WEBHOOK_SECRET_BYTES = 24
TENANT_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
MAX_IDEMPOTENCY_KEY_CHARS = 255
# Open mode (no keys): every job belongs to this tenant, and the caller sees them all.
OPEN_TENANT = ""


class InvalidTenant(ValueError):
    """A tenant name outside ``TENANT_PATTERN``."""


def check_tenant(name: str) -> str:
    """``name`` when it is a valid tenant name (letters, digits, ``_.-``, at most 64)."""
    if not TENANT_PATTERN.match(name):
        raise InvalidTenant(f"tenant must match {TENANT_PATTERN.pattern}, got {name[:80]!r}")
    return name


@dataclass(frozen=True, slots=True)
class ApiKey:
    """A stored key: its id (public, logged), tenant, role and the hash of its secret."""

    id: str
    tenant: str
    admin: bool
    secret_sha256: str
    created_at: float
    label: str = ""
    revoked_at: float | None = None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


@dataclass(frozen=True, slots=True)
class Tenant:
    """A tenant's webhook settings (the secret signs every delivery to it)."""

    name: str
    webhook_secret: str
    webhook_url: str | None = None


@dataclass(frozen=True, slots=True)
class IdempotencyEntry:
    """What one Idempotency-Key of a tenant was first used for."""

    fingerprint: str
    job_id: str
    created_at: float


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def new_key(tenant: str, *, admin: bool = False, label: str = "",
            now: float | None = None) -> tuple[str, ApiKey]:
    """A fresh plaintext key and its stored record."""
    key_id = secrets.token_hex(KEY_ID_BYTES)
    secret = secrets.token_urlsafe(KEY_SECRET_BYTES)
    record = ApiKey(id=key_id, tenant=check_tenant(tenant), admin=admin,
                    secret_sha256=_sha256(secret), created_at=time.time() if now is None else now,
                    label=label)
    return f"{KEY_PREFIX}{key_id}_{secret}", record


def split_key(plaintext: str) -> tuple[str, str] | None:
    """(key id, secret) of a well-formed key, else None."""
    if not plaintext.startswith(KEY_PREFIX):
        return None
    key_id, sep, secret = plaintext[len(KEY_PREFIX):].partition("_")
    if not sep or len(key_id) != 2 * KEY_ID_BYTES or not secret or len(secret) > 128:
        return None
    return key_id, secret


def secret_matches(record: ApiKey, secret: str) -> bool:
    return hmac.compare_digest(record.secret_sha256, _sha256(secret))


def new_webhook_secret() -> str:
    """A Standard Webhooks secret: ``whsec_`` + base64 of random bytes."""
    return "whsec_" + base64.b64encode(secrets.token_bytes(WEBHOOK_SECRET_BYTES)).decode()


class AccessStore(Protocol):
    """Keys, tenants and idempotency records; shared by every API process and the CLI."""

    def add_key(self, key: ApiKey) -> None:
        """Store a new key (and create its tenant when new)."""

    def get_key(self, key_id: str) -> ApiKey | None:
        """The key record, revoked or not."""

    def keys(self) -> list[ApiKey]:
        """Every key, oldest first."""

    def revoke_key(self, key_id: str, now: float) -> ApiKey | None:
        """Mark the key revoked; the record, or None when unknown."""

    def has_active_keys(self) -> bool:
        """True once any unrevoked key exists (open mode ends)."""

    def tenant(self, name: str) -> Tenant | None:
        """The tenant, or None when it has never had a key."""

    def ensure_tenant(self, name: str) -> Tenant:
        """The tenant, created with a fresh webhook secret when absent."""

    def set_webhook_url(self, name: str, url: str | None) -> Tenant:
        """Set (or clear) the tenant's webhook URL."""

    def claim_idempotency(self, tenant: str, key: str, entry: IdempotencyEntry,
                          ttl_s: float) -> IdempotencyEntry | None:
        """Record ``entry`` for (tenant, key) unless one exists; None when claimed, else the
        existing entry."""

    def replace_idempotency(self, tenant: str, key: str, entry: IdempotencyEntry,
                            ttl_s: float) -> None:
        """Overwrite the entry of (tenant, key)."""

    def peek_idempotency(self, tenant: str, key: str) -> IdempotencyEntry | None:
        """The live entry of (tenant, key), if any."""

    def release_idempotency(self, tenant: str, key: str, job_id: str) -> None:
        """Drop the entry of (tenant, key) if it still names ``job_id``."""

    def take_token(self, bucket: str, rate_per_s: float, burst: int, now: float) -> float:
        """Spend one request from the token bucket; 0 when allowed, else seconds to wait."""


def _bucket_step(tokens: float, stamp: float, rate: float, burst: int,
                 now: float) -> tuple[float, float]:
    """(tokens left after spending one, wait seconds) of a token bucket; wait 0 = allowed."""
    tokens = min(float(burst), tokens + max(0.0, now - stamp) * rate)
    if tokens >= 1.0:
        return tokens - 1.0, 0.0
    return tokens, (1.0 - tokens) / rate


_BUCKET_SCRIPT = """
local state = redis.call('HMGET', KEYS[1], 'tokens', 'stamp')
local rate, burst, now = tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3])
local tokens = tonumber(state[1]) or burst
local stamp = tonumber(state[2]) or now
tokens = math.min(burst, tokens + math.max(0, now - stamp) * rate)
local wait = 0
if tokens >= 1 then tokens = tokens - 1 else wait = (1 - tokens) / rate end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'stamp', tostring(now))
redis.call('PEXPIRE', KEYS[1], math.ceil(1000 * burst / rate) + 1000)
return tostring(wait)
"""


class RedisAccessStore:
    """Access records in Redis: ``P:auth:key:ID`` and ``P:auth:tenant:NAME`` (JSON strings),
    ``P:auth:keys`` (set of ids), ``P:auth:idem:TENANT:SHA`` (with a TTL), rate buckets."""

    def __init__(self, client: redis.Redis, prefix: str) -> None:
        self._r = client
        self._p = f"{prefix}:auth:"
        self._bucket = client.register_script(_BUCKET_SCRIPT)

    def add_key(self, key: ApiKey) -> None:
        self.ensure_tenant(key.tenant)
        pipe = self._r.pipeline(transaction=True)
        pipe.set(self._p + "key:" + key.id, json.dumps(asdict(key)))
        pipe.sadd(self._p + "keys", key.id)
        pipe.execute()

    def get_key(self, key_id: str) -> ApiKey | None:
        raw = self._r.get(self._p + "key:" + key_id)
        return ApiKey(**json.loads(raw)) if raw else None

    def keys(self) -> list[ApiKey]:
        ids = sorted(str(i) for i in self._r.smembers(self._p + "keys"))
        found = [self.get_key(i) for i in ids]
        return sorted((k for k in found if k), key=lambda k: (k.created_at, k.id))

    def revoke_key(self, key_id: str, now: float) -> ApiKey | None:
        key = self.get_key(key_id)
        if key is None:
            return None
        if key.active:
            key = ApiKey(**{**asdict(key), "revoked_at": now})
            self._r.set(self._p + "key:" + key.id, json.dumps(asdict(key)))
        return key

    def has_active_keys(self) -> bool:
        return any(k.active for k in self.keys())

    def tenant(self, name: str) -> Tenant | None:
        raw = self._r.get(self._p + "tenant:" + name)
        return Tenant(**json.loads(raw)) if raw else None

    def ensure_tenant(self, name: str) -> Tenant:
        fresh = Tenant(name=check_tenant(name), webhook_secret=new_webhook_secret())
        self._r.set(self._p + "tenant:" + name, json.dumps(asdict(fresh)), nx=True)
        return self.tenant(name) or fresh

    def set_webhook_url(self, name: str, url: str | None) -> Tenant:
        tenant = Tenant(**{**asdict(self.ensure_tenant(name)), "webhook_url": url})
        self._r.set(self._p + "tenant:" + name, json.dumps(asdict(tenant)))
        return tenant

    def _idem(self, tenant: str, key: str) -> str:
        return f"{self._p}idem:{tenant}:{_sha256(key)}"

    def claim_idempotency(self, tenant: str, key: str, entry: IdempotencyEntry,
                          ttl_s: float) -> IdempotencyEntry | None:
        name = self._idem(tenant, key)
        if self._r.set(name, json.dumps(asdict(entry)), nx=True, px=int(ttl_s * 1000)):
            return None
        return self.peek_idempotency(tenant, key) or entry

    def replace_idempotency(self, tenant: str, key: str, entry: IdempotencyEntry,
                            ttl_s: float) -> None:
        self._r.set(self._idem(tenant, key), json.dumps(asdict(entry)), px=int(ttl_s * 1000))

    def peek_idempotency(self, tenant: str, key: str) -> IdempotencyEntry | None:
        raw = self._r.get(self._idem(tenant, key))
        return IdempotencyEntry(**json.loads(raw)) if raw else None

    def release_idempotency(self, tenant: str, key: str, job_id: str) -> None:
        current = self.peek_idempotency(tenant, key)
        if current is not None and current.job_id == job_id:
            self._r.delete(self._idem(tenant, key))

    def take_token(self, bucket: str, rate_per_s: float, burst: int, now: float) -> float:
        return float(self._bucket(keys=[self._p + "rate:" + bucket], args=[rate_per_s, burst, now]))


_SQLITE_SCHEMA = """
CREATE TABLE IF NOT EXISTS api_keys (id TEXT PRIMARY KEY, record TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tenants (name TEXT PRIMARY KEY, record TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS idempotency (
    tenant TEXT NOT NULL, key_sha256 TEXT NOT NULL, record TEXT NOT NULL,
    expires_at REAL NOT NULL, PRIMARY KEY (tenant, key_sha256)
);
"""


class SqliteAccessStore:
    """Access records in tables of the embedded ``jobs.sqlite``; rate buckets in memory
    (embedded mode has one API process)."""

    def __init__(self, path: Path) -> None:
        self._path = Path(path)
        self._path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._con().executescript(_SQLITE_SCHEMA)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._bucket_lock = threading.Lock()

    def _con(self) -> sqlite3.Connection:
        return sqlite_connection(self._local, self._path)

    def _tx(self) -> AbstractContextManager[sqlite3.Connection]:
        return sqlite_transaction(self._con())

    def _put_key(self, con: sqlite3.Connection, key: ApiKey) -> None:
        con.execute("INSERT OR REPLACE INTO api_keys (id, record) VALUES (?, ?)",
                    (key.id, json.dumps(asdict(key))))

    def add_key(self, key: ApiKey) -> None:
        self.ensure_tenant(key.tenant)
        with self._tx() as con:
            self._put_key(con, key)

    def get_key(self, key_id: str) -> ApiKey | None:
        row = self._con().execute("SELECT record FROM api_keys WHERE id = ?", (key_id,)).fetchone()
        return ApiKey(**json.loads(row[0])) if row else None

    def keys(self) -> list[ApiKey]:
        rows = self._con().execute("SELECT record FROM api_keys").fetchall()
        return sorted((ApiKey(**json.loads(r[0])) for r in rows), key=lambda k: (k.created_at, k.id))

    def revoke_key(self, key_id: str, now: float) -> ApiKey | None:
        with self._tx() as con:
            row = con.execute("SELECT record FROM api_keys WHERE id = ?", (key_id,)).fetchone()
            if row is None:
                return None
            key = ApiKey(**json.loads(row[0]))
            if key.active:
                key = ApiKey(**{**asdict(key), "revoked_at": now})
                self._put_key(con, key)
        return key

    def has_active_keys(self) -> bool:
        return any(k.active for k in self.keys())

    def tenant(self, name: str) -> Tenant | None:
        row = self._con().execute("SELECT record FROM tenants WHERE name = ?", (name,)).fetchone()
        return Tenant(**json.loads(row[0])) if row else None

    def ensure_tenant(self, name: str) -> Tenant:
        fresh = Tenant(name=check_tenant(name), webhook_secret=new_webhook_secret())
        with self._tx() as con:
            con.execute("INSERT OR IGNORE INTO tenants (name, record) VALUES (?, ?)",
                        (name, json.dumps(asdict(fresh))))
        return self.tenant(name) or fresh

    def set_webhook_url(self, name: str, url: str | None) -> Tenant:
        tenant = Tenant(**{**asdict(self.ensure_tenant(name)), "webhook_url": url})
        with self._tx() as con:
            con.execute("UPDATE tenants SET record = ? WHERE name = ?",
                        (json.dumps(asdict(tenant)), name))
        return tenant

    def claim_idempotency(self, tenant: str, key: str, entry: IdempotencyEntry,
                          ttl_s: float) -> IdempotencyEntry | None:
        with self._tx() as con:
            row = con.execute(
                "SELECT record FROM idempotency WHERE tenant = ? AND key_sha256 = ? "
                "AND expires_at >= ?", (tenant, _sha256(key), time.time())).fetchone()
            if row is not None:
                return IdempotencyEntry(**json.loads(row[0]))
            self._write_idem(con, tenant, key, entry, ttl_s)
        return None

    def _write_idem(self, con: sqlite3.Connection, tenant: str, key: str,
                    entry: IdempotencyEntry, ttl_s: float) -> None:
        con.execute("DELETE FROM idempotency WHERE expires_at < ?", (time.time(),))
        con.execute("INSERT OR REPLACE INTO idempotency (tenant, key_sha256, record, expires_at) "
                    "VALUES (?, ?, ?, ?)", (tenant, _sha256(key), json.dumps(asdict(entry)),
                                            time.time() + ttl_s))

    def replace_idempotency(self, tenant: str, key: str, entry: IdempotencyEntry,
                            ttl_s: float) -> None:
        with self._tx() as con:
            self._write_idem(con, tenant, key, entry, ttl_s)

    def peek_idempotency(self, tenant: str, key: str) -> IdempotencyEntry | None:
        row = self._con().execute(
            "SELECT record FROM idempotency WHERE tenant = ? AND key_sha256 = ? AND expires_at >= ?",
            (tenant, _sha256(key), time.time())).fetchone()
        return IdempotencyEntry(**json.loads(row[0])) if row else None

    def release_idempotency(self, tenant: str, key: str, job_id: str) -> None:
        with self._tx() as con:
            row = con.execute("SELECT record FROM idempotency WHERE tenant = ? AND key_sha256 = ?",
                              (tenant, _sha256(key))).fetchone()
            if row is not None and json.loads(row[0])["job_id"] == job_id:
                con.execute("DELETE FROM idempotency WHERE tenant = ? AND key_sha256 = ?",
                            (tenant, _sha256(key)))

    def take_token(self, bucket: str, rate_per_s: float, burst: int, now: float) -> float:
        with self._bucket_lock:
            tokens, stamp = self._buckets.get(bucket, (float(burst), now))
            tokens, wait = _bucket_step(tokens, stamp, rate_per_s, burst, now)
            self._buckets[bucket] = (tokens, now)
            if len(self._buckets) > 100_000:  # forget idle buckets (they refill to full anyway)
                self._buckets = {k: v for k, v in self._buckets.items()
                                 if now - v[1] < burst / rate_per_s}
            return wait


def open_access_store(settings: Settings, jobs: Any = None) -> AccessStore:
    """The access store beside the job store the settings select."""
    store = jobs if jobs is not None else open_store(settings)
    if isinstance(store, RedisJobStore):
        return RedisAccessStore(store.client, settings.key_prefix)
    if isinstance(store, SqliteJobStore):
        return SqliteAccessStore(store.path)
    raise TypeError(f"no access store for {type(store).__name__}")


def describe_key(key: ApiKey) -> dict[str, Any]:
    """A key as ``keys list`` shows it (never the secret or its hash)."""
    return {"id": key.id, "tenant": key.tenant, "admin": key.admin, "label": key.label,
            "created_at": key.created_at, "revoked_at": key.revoked_at}
