"""Job records and the stores that hold them: the source of truth for every job's state.

Two implementations of one interface: :class:`RedisJobStore` (one hash per job, sorted-set
indexes, status changes by a Lua compare-and-set) and :class:`SqliteJobStore` (embedded mode,
compare-and-set inside ``BEGIN IMMEDIATE``). Job ids sort by creation time, so listing is
newest first with the last id as the cursor. Imports neither FastAPI nor Celery.
"""

from __future__ import annotations

import builtins
import contextlib
import dataclasses
import json
import os
import secrets
import sqlite3
import threading
import time
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, cast

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from autoragdoll.service.settings import Settings

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED = "queued", "running", "succeeded", "failed", "canceled"
STATUSES: tuple[str, ...] = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED)
FINAL: frozenset[str] = frozenset({SUCCEEDED, FAILED, CANCELED})
UNFINISHED: frozenset[str] = frozenset({QUEUED, RUNNING})
# Hash fields kept as plain strings (compared inside the Lua script); the rest are JSON.
_RAW_FIELDS = frozenset({"id", "status", "token", "tenant"})
SQLITE_BUSY_TIMEOUT_S = 30.0
SQLITE_MAX_PARAMS = 500  # ids per IN (...) query, well under SQLite's variable limit
# Redis outages shorter than roughly this many retries (backoff capped at 0.5 s, ~15 s) are
# ridden out, so a restart of Redis does not fail the running jobs.
REDIS_RETRIES = 30
REDIS_BACKOFF_CAP_S = 0.5
REDIS_BACKOFF_BASE_S = 0.05
JOB_ID_RANDOM_BYTES = 10


def new_job_id(now: float | None = None) -> str:
    """A 32-hex-digit id whose lexical order is creation order (ms timestamp + random)."""
    ms = int((time.time() if now is None else now) * 1000)
    return f"{ms:012x}{secrets.token_hex(JOB_ID_RANDOM_BYTES)}"


def is_job_id(value: str) -> bool:
    """True for a well-formed job id (so malformed ids are 404 without a store lookup)."""
    return len(value) == 32 and all(c in "0123456789abcdef" for c in value)


@dataclass(frozen=True, slots=True)
class JobRecord:
    """One job. Times are epoch seconds; ``token`` names the attempt that owns a running job,
    ``lease_until`` when that claim lapses unless its worker renews it.

    artifacts : name -> {"size": int, "sha256": str}, set when the job succeeds
    error : the failure record of :func:`autoragdoll.service.problems.error_record`
    tenant, key_id, client : who submitted it (tenant name, API key id, client address)
    webhooks : delivery attempts, each {"url", "event", "attempt", "at", "status_code",
        "error", "delivered"}
    """

    id: str
    status: str
    filename: str
    file_type: str
    size: int
    options: dict[str, Any]
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None
    expires_at: float | None = None
    stage: str | None = None
    stage_index: int = 0
    stage_total: int = 0
    stage_fraction: float = 0.0
    attempts: int = 0
    token: str = ""
    worker: str = ""
    lease_until: float | None = None
    error: dict[str, Any] | None = None
    timings: dict[str, Any] | None = None
    artifacts: dict[str, dict[str, Any]] | None = field(default=None)
    tenant: str = ""
    key_id: str = ""
    client: str = ""
    callback_url: str | None = None
    webhooks: list[dict[str, Any]] | None = None

    def to_fields(self) -> dict[str, str]:
        """Flat string mapping for a Redis hash (JSON values except id/status/token)."""
        out: dict[str, str] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = value if f.name in _RAW_FIELDS else json.dumps(value)
        return out

    @classmethod
    def from_fields(cls, fields: dict[str, str]) -> JobRecord:
        """Inverse of :meth:`to_fields`."""
        kwargs: dict[str, Any] = {k: (v if k in _RAW_FIELDS else json.loads(v))
                                  for k, v in fields.items()}
        return cls(**kwargs)


def encode_changes(changes: dict[str, Any]) -> dict[str, str]:
    """Field changes in :meth:`JobRecord.to_fields` form."""
    return {k: (v if k in _RAW_FIELDS else json.dumps(v)) for k, v in changes.items()}


@dataclass(frozen=True, slots=True)
class Caps:
    """Admission limits checked atomically with a job's creation."""

    tenant_active: int
    queued: int


class OverCap(Exception):
    """A job was not created: ``which`` ("tenant" or "queue") had ``count`` >= ``limit``."""

    def __init__(self, which: str, count: int, limit: int) -> None:
        super().__init__(f"{which}: {count} >= {limit}")
        self.which, self.count, self.limit = which, count, limit


_CREATE_CAPPED_SCRIPT = """
local active = redis.call('ZCARD', KEYS[2]) + redis.call('ZCARD', KEYS[3])
if active >= tonumber(ARGV[1]) then return {'tenant', active} end
local queued = redis.call('ZCARD', KEYS[4])
if queued >= tonumber(ARGV[2]) then return {'queue', queued} end
redis.call('HSET', KEYS[1], unpack(cjson.decode(ARGV[3])))
for i = 4, 7 do redis.call('ZADD', KEYS[i], 0, ARGV[4]) end
return {'ok', 0}
"""


class JobStore(Protocol):
    """Where job records live. ``update`` is the only way a record changes after creation."""

    def create(self, job: JobRecord, caps: Caps | None = None) -> None:
        """Insert a new record (status queued). With ``caps``, atomically: raise
        :class:`OverCap` instead when the job's tenant already has ``caps.tenant_active``
        queued or running jobs, or ``caps.queued`` jobs are queued in all."""

    def get(self, job_id: str) -> JobRecord | None:
        """The record, or None when the id is unknown."""

    def update(
        self, job_id: str, *, expect: Collection[str], changes: dict[str, Any],
        token: str | None = None, new_attempt: bool = False,
    ) -> JobRecord | None:
        """Compare-and-set: apply ``changes`` only if the status is in ``expect`` (and the
        token matches when given); ``new_attempt`` also adds one to ``attempts``. Returns
        the new record, or None when the condition failed or the id is unknown."""

    def list(self, *, status: str | None, cursor: str | None, limit: int,
             tenant: str | None = None) -> builtins.list[JobRecord]:
        """Up to ``limit`` records, newest first, with ids below ``cursor`` (of ``tenant``
        only, when given)."""

    def count(self, statuses: Collection[str], tenant: str | None = None) -> int:
        """How many records have one of ``statuses`` (of ``tenant`` only, when given)."""

    def delete(self, job_id: str) -> None:
        """Remove the record and its index entries (no error when absent)."""

    def expired(self, now: float, limit: int) -> builtins.list[str]:
        """Ids of records whose ``expires_at`` is before ``now``."""

    def known(self, ids: Collection[str]) -> set[str]:
        """The subset of ``ids`` that have a record."""

    def ping(self) -> None:
        """Raise when the store is unreachable."""


_CAS_SCRIPT = """
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return false end
local ok = false
for _, s in ipairs(cjson.decode(ARGV[2])) do if s == cur then ok = true end end
if not ok then return false end
if ARGV[3] ~= '' and redis.call('HGET', KEYS[1], 'token') ~= ARGV[3] then return false end
if ARGV[4] == '1' then redis.call('HINCRBY', KEYS[1], 'attempts', 1) end
local changes = cjson.decode(ARGV[5])
for k, v in pairs(changes) do redis.call('HSET', KEYS[1], k, v) end
local new = redis.call('HGET', KEYS[1], 'status')
if new ~= cur then
  local t = ARGV[1] .. 't:' .. (redis.call('HGET', KEYS[1], 'tenant') or '') .. ':'
  redis.call('ZREM', ARGV[1] .. cur, ARGV[6])
  redis.call('ZADD', ARGV[1] .. new, 0, ARGV[6])
  redis.call('ZREM', t .. cur, ARGV[6])
  redis.call('ZADD', t .. new, 0, ARGV[6])
end
if changes['expires_at'] and changes['expires_at'] ~= 'null' then
  redis.call('ZADD', ARGV[1] .. 'expiry', tonumber(changes['expires_at']), ARGV[6])
end
return redis.call('HGETALL', KEYS[1])
"""


class RedisJobStore:
    """Job records in Redis: ``P:job:ID`` hashes, ``P:idx:all|<status>`` lex-ordered sets,
    the same per tenant as ``P:idx:t:<tenant>:all|<status>``, and ``P:idx:expiry`` scored
    by expiry time."""

    def __init__(self, client: redis.Redis, prefix: str, probe: redis.Redis | None = None) -> None:
        self._r = client
        self._probe = probe or client
        self._p = prefix
        self._cas = client.register_script(_CAS_SCRIPT)
        self._create_capped_script = client.register_script(_CREATE_CAPPED_SCRIPT)

    @classmethod
    def from_url(cls, url: str, prefix: str) -> RedisJobStore:
        retry = Retry(ExponentialBackoff(cap=REDIS_BACKOFF_CAP_S, base=REDIS_BACKOFF_BASE_S),
                      REDIS_RETRIES)
        client = redis.Redis.from_url(
            url, decode_responses=True, socket_timeout=10, socket_connect_timeout=5,
            health_check_interval=30, retry=retry,
            retry_on_error=[redis.ConnectionError, redis.TimeoutError])
        probe = redis.Redis.from_url(url, socket_timeout=2, socket_connect_timeout=1)
        return cls(client, prefix, probe)

    @property
    def client(self) -> redis.Redis:
        """The Redis client (shared with the access store)."""
        return self._r

    def _key(self, job_id: str) -> str:
        return f"{self._p}:job:{job_id}"

    def _tidx(self, tenant: str) -> str:
        return f"{self._p}:idx:t:{tenant}:"

    @property
    def _idx(self) -> str:
        return f"{self._p}:idx:"

    def create(self, job: JobRecord, caps: Caps | None = None) -> None:
        if caps is not None:
            self._create_capped(job, caps)
            return
        pipe = self._r.pipeline(transaction=True)
        mapping: dict[Any, Any] = job.to_fields()
        pipe.hset(self._key(job.id), mapping=mapping)
        for idx in (self._idx, self._tidx(job.tenant)):
            pipe.zadd(idx + "all", {job.id: 0})
            pipe.zadd(idx + job.status, {job.id: 0})
        pipe.execute()

    def _create_capped(self, job: JobRecord, caps: Caps) -> None:
        tidx = self._tidx(job.tenant)
        flat = [v for pair in job.to_fields().items() for v in pair]
        keys = [self._key(job.id), tidx + QUEUED, tidx + RUNNING, self._idx + QUEUED,
                self._idx + "all", tidx + "all", tidx + job.status]
        which, count = self._create_capped_script(
            keys=keys, args=[caps.tenant_active, caps.queued, json.dumps(flat), job.id])
        if which != "ok":
            limit = caps.tenant_active if which == "tenant" else caps.queued
            raise OverCap(str(which), int(count), limit)

    def get(self, job_id: str) -> JobRecord | None:
        fields = cast("dict[str, str]", self._r.hgetall(self._key(job_id)))
        return JobRecord.from_fields(fields) if fields else None

    def update(
        self, job_id: str, *, expect: Collection[str], changes: dict[str, Any],
        token: str | None = None, new_attempt: bool = False,
    ) -> JobRecord | None:
        args = [self._idx, json.dumps(list(expect)), token or "", "1" if new_attempt else "0",
                json.dumps(encode_changes(changes)), job_id]
        flat = self._cas(keys=[self._key(job_id)], args=args)
        if not flat:
            return None
        return JobRecord.from_fields(dict(zip(flat[::2], flat[1::2], strict=True)))

    def list(self, *, status: str | None, cursor: str | None, limit: int,
             tenant: str | None = None) -> builtins.list[JobRecord]:
        key = (self._idx if tenant is None else self._tidx(tenant)) + (status or "all")
        top = f"({cursor}" if cursor else "+"
        out: builtins.list[JobRecord] = []
        while len(out) < limit:
            ids = cast("builtins.list[str]",
                       self._r.zrevrangebylex(key, top, "-", start=0, num=limit - len(out)))
            if not ids:
                break
            pipe = self._r.pipeline(transaction=False)
            for job_id in ids:
                pipe.hgetall(self._key(job_id))
            for job_id, fields in zip(ids, pipe.execute(), strict=True):
                if fields:
                    out.append(JobRecord.from_fields(fields))
                else:  # index entry of a record deleted concurrently
                    self._r.zrem(key, job_id)
            top = f"({ids[-1]}"
        return out

    def count(self, statuses: Collection[str], tenant: str | None = None) -> int:
        idx = self._idx if tenant is None else self._tidx(tenant)
        pipe = self._r.pipeline(transaction=False)
        for status in statuses:
            pipe.zcard(idx + status)
        return int(sum(pipe.execute()))

    def delete(self, job_id: str) -> None:
        tenant = cast("str | None", self._r.hget(self._key(job_id), "tenant")) or ""
        pipe = self._r.pipeline(transaction=True)
        pipe.delete(self._key(job_id))
        for name in ("all", "expiry", *STATUSES):
            pipe.zrem(self._idx + name, job_id)
        for name in ("all", *STATUSES):
            pipe.zrem(self._tidx(tenant) + name, job_id)
        pipe.execute()

    def expired(self, now: float, limit: int) -> builtins.list[str]:
        return cast("builtins.list[str]", list(
            self._r.zrangebyscore(self._idx + "expiry", "-inf", now, start=0, num=limit)))

    def known(self, ids: Collection[str]) -> set[str]:
        wanted = list(ids)
        pipe = self._r.pipeline(transaction=False)
        for job_id in wanted:
            pipe.exists(self._key(job_id))
        return {j for j, n in zip(wanted, pipe.execute(), strict=True) if n}

    def ping(self) -> None:
        """Answer at once (no retries), for readiness probes."""
        self._probe.ping()


_SQLITE_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    status TEXT NOT NULL,
    token TEXT NOT NULL DEFAULT '',
    expires_at REAL,
    record TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status, id);
CREATE INDEX IF NOT EXISTS jobs_expiry ON jobs (expires_at);
CREATE TABLE IF NOT EXISTS ping (id INTEGER PRIMARY KEY, at REAL NOT NULL);
"""
# Added after the first release: the tenant column (and its index) on an older file.
_SQLITE_TENANT_COLUMN = "ALTER TABLE jobs ADD COLUMN tenant TEXT NOT NULL DEFAULT ''"
_SQLITE_TENANT_INDEX = "CREATE INDEX IF NOT EXISTS jobs_tenant ON jobs (tenant, status, id)"


def sqlite_connection(local: threading.local, path: Path) -> sqlite3.Connection:
    """This process's and thread's connection to the SQLite file ``path`` (WAL, full sync),
    kept on ``local``; never shared across a fork."""
    con: sqlite3.Connection | None = getattr(local, "con", None)
    if con is None or local.pid != os.getpid():
        con = sqlite3.connect(path, timeout=SQLITE_BUSY_TIMEOUT_S, isolation_level=None,
                              check_same_thread=False)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=FULL")
        local.con, local.pid = con, os.getpid()
    return con


@contextmanager
def sqlite_transaction(con: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` on ``con``, rolled back on any exception."""
    con.execute("BEGIN IMMEDIATE")
    try:
        yield con
    except BaseException:
        con.execute("ROLLBACK")
        raise
    con.execute("COMMIT")


class SqliteJobStore:
    """Job records in one SQLite file (WAL), shared by the API and worker processes."""

    def __init__(self, path: Path) -> None:
        self._path = Path(path)
        self._path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        con = self._con()
        con.executescript(_SQLITE_SCHEMA)
        columns = {row[1] for row in con.execute("PRAGMA table_info(jobs)")}
        if "tenant" not in columns:
            with contextlib.suppress(sqlite3.OperationalError):  # another process added it
                con.execute(_SQLITE_TENANT_COLUMN)
        con.execute(_SQLITE_TENANT_INDEX)

    @property
    def path(self) -> Path:
        """The SQLite file (shared with the access store)."""
        return self._path

    def _con(self) -> sqlite3.Connection:
        return sqlite_connection(self._local, self._path)

    def _tx(self) -> contextlib.AbstractContextManager[sqlite3.Connection]:
        return sqlite_transaction(self._con())

    def create(self, job: JobRecord, caps: Caps | None = None) -> None:
        with self._tx() as con:
            if caps is not None:
                self._check_caps(con, job.tenant, caps)
            con.execute(
                "INSERT INTO jobs (id, status, token, expires_at, tenant, record) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (job.id, job.status, job.token, job.expires_at, job.tenant,
                 json.dumps(job.to_fields())),
            )

    @staticmethod
    def _check_caps(con: sqlite3.Connection, tenant: str, caps: Caps) -> None:
        active = con.execute("SELECT COUNT(*) FROM jobs WHERE tenant = ? AND status IN (?, ?)",
                             (tenant, QUEUED, RUNNING)).fetchone()[0]
        if active >= caps.tenant_active:
            raise OverCap("tenant", int(active), caps.tenant_active)
        queued = con.execute("SELECT COUNT(*) FROM jobs WHERE status = ?", (QUEUED,)).fetchone()[0]
        if queued >= caps.queued:
            raise OverCap("queue", int(queued), caps.queued)

    def get(self, job_id: str) -> JobRecord | None:
        row = self._con().execute("SELECT record FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return JobRecord.from_fields(json.loads(row[0])) if row else None

    def update(
        self, job_id: str, *, expect: Collection[str], changes: dict[str, Any],
        token: str | None = None, new_attempt: bool = False,
    ) -> JobRecord | None:
        with self._tx() as con:
            row = con.execute("SELECT record FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            fields = json.loads(row[0])
            if fields["status"] not in expect or (token and fields["token"] != token):
                return None
            if new_attempt:
                fields["attempts"] = json.dumps(json.loads(fields["attempts"]) + 1)
            fields.update(encode_changes(changes))
            job = JobRecord.from_fields(fields)
            con.execute(
                "UPDATE jobs SET status = ?, token = ?, expires_at = ?, record = ? WHERE id = ?",
                (job.status, job.token, job.expires_at, json.dumps(fields), job_id),
            )
        return job

    def list(self, *, status: str | None, cursor: str | None, limit: int,
             tenant: str | None = None) -> builtins.list[JobRecord]:
        sql, args = "SELECT record FROM jobs WHERE id < ?", [cursor or "g"]
        if status:
            sql += " AND status = ?"
            args.append(status)
        if tenant is not None:
            sql += " AND tenant = ?"
            args.append(tenant)
        rows = self._con().execute(sql + " ORDER BY id DESC LIMIT ?", (*args, limit)).fetchall()
        return [JobRecord.from_fields(json.loads(r[0])) for r in rows]

    def count(self, statuses: Collection[str], tenant: str | None = None) -> int:
        wanted = list(statuses)
        sql = f"SELECT COUNT(*) FROM jobs WHERE status IN ({','.join('?' * len(wanted))})"
        if tenant is not None:
            sql += " AND tenant = ?"
            wanted.append(tenant)
        return int(self._con().execute(sql, wanted).fetchone()[0])

    def delete(self, job_id: str) -> None:
        with self._tx() as con:
            con.execute("DELETE FROM jobs WHERE id = ?", (job_id,))

    def expired(self, now: float, limit: int) -> builtins.list[str]:
        rows = self._con().execute(
            "SELECT id FROM jobs WHERE expires_at IS NOT NULL AND expires_at < ? LIMIT ?",
            (now, limit),
        ).fetchall()
        return [r[0] for r in rows]

    def known(self, ids: Collection[str]) -> set[str]:
        wanted, found = list(ids), set[str]()
        for i in range(0, len(wanted), SQLITE_MAX_PARAMS):
            batch = wanted[i:i + SQLITE_MAX_PARAMS]
            marks = ",".join("?" * len(batch))
            rows = self._con().execute(f"SELECT id FROM jobs WHERE id IN ({marks})", batch)
            found.update(r[0] for r in rows)
        return found

    def ping(self) -> None:
        """A real write, so a store that cannot record state changes is not ready."""
        with self._tx() as con:
            con.execute("INSERT OR REPLACE INTO ping (id, at) VALUES (1, ?)", (time.time(),))


def open_store(settings: Settings) -> JobStore:
    """The job store the settings select: Redis when configured, else SQLite in data_dir."""
    if settings.redis_url:
        return RedisJobStore.from_url(settings.redis_url, settings.key_prefix)
    return SqliteJobStore(settings.jobs_db)
