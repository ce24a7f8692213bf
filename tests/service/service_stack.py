"""Test harness for the service and worker: real Redis, real Celery worker and uvicorn
subprocesses, sample meshes as upload bytes, polling helpers. Shared by tests/service and
tests/worker (the latter puts this directory on sys.path).

Every subprocess (worker, API, direct pipeline and CLI runs) imports the code from one
frozen copy of the packages taken when the session first needs it, so artifacts of the
service and of a direct run are byte-compared on the same code even while others edit
the working tree.
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import redis
from fastapi.testclient import TestClient

from autoragdoll.pipeline import samples
from autoragdoll.service.app import create_app
from autoragdoll.service.jobstore import JobRecord, JobStore, open_store
from autoragdoll.service.settings import Settings
from autoragdoll.service.storage import Storage, open_storage

REPO = Path(__file__).resolve().parents[2]
SHARED_REDIS = ("127.0.0.1", 6379)
TEST_REDIS_DB = 11  # a database of its own; every key also carries a per-session prefix
READY_TIMEOUT_S = 60.0
JOB_TIMEOUT_S = 120.0
CODE_PACKAGES = ("pipeline", "service", "worker")
DIRECT_RUN_TIMEOUT_S = 300.0


@functools.cache
def code_snapshot() -> Path:
    """A private copy of the packages, made once per process and removed at exit."""
    root = Path(tempfile.mkdtemp(prefix="autoragdoll-code-"))
    for package in CODE_PACKAGES:
        shutil.copytree(REPO / package, root / "autoragdoll" / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    atexit.register(shutil.rmtree, root, True)
    return root


def run_snapshot_python(script: str, *args: str) -> None:
    """``python -c script args...`` on the code snapshot; AssertionError when it fails."""
    done = subprocess.run([sys.executable, "-c", script, *args], cwd=code_snapshot(),
                          env=env_of({}), capture_output=True, text=True,
                          timeout=DIRECT_RUN_TIMEOUT_S)
    assert done.returncode == 0, f"snapshot run failed:\n{done.stdout}\n{done.stderr}"


_DIRECT_RUN = """
import json, pathlib, sys
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
src, file_type, options, out = sys.argv[1:5]
result = run_pipeline(MeshSource(pathlib.Path(src).read_bytes(), file_type),
                      PipelineOptions(**json.loads(options)))
for name, blob in result.artifacts.items():
    (pathlib.Path(out) / name).write_bytes(blob)
"""


@functools.cache
def _direct_run(digest: str, src: Path, file_type: str, options: str) -> dict[str, bytes]:
    out = Path(tempfile.mkdtemp(prefix="autoragdoll-direct-"))
    try:
        run_snapshot_python(_DIRECT_RUN, str(src), file_type, options, str(out))
        return {p.name: p.read_bytes() for p in out.iterdir()}
    finally:
        shutil.rmtree(out, ignore_errors=True)


def direct_artifacts(data: bytes, file_type: str,
                     options: dict[str, Any] | None = None) -> dict[str, bytes]:
    """Artifacts of ``run_pipeline`` on ``data`` run directly (no queue) on the same code
    snapshot the workers run; cached per input and options."""
    digest = hashlib.sha256(data).hexdigest()
    src = code_snapshot() / f"input-{digest[:16]}.{file_type}"
    if not src.exists():
        src.write_bytes(data)
    return dict(_direct_run(digest, src, file_type, json.dumps(options or {}, sort_keys=True)))


_CLI_RUN = """
import sys
from autoragdoll.service.cli import main
pairs = sys.argv[1:]
codes = [main(["rig", pairs[i], "-o", pairs[i + 1]]) for i in range(0, len(pairs), 2)]
sys.exit(max(codes))
"""


def cli_rig(files_and_outs: list[tuple[Path, Path]]) -> None:
    """``autoragdoll rig FILE -o OUT`` for each pair, on the code snapshot."""
    run_snapshot_python(_CLI_RUN, *(str(p) for pair in files_and_outs for p in pair))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], Any], timeout: float, interval: float = 0.05,
             what: str = "condition") -> Any:
    """Poll ``predicate`` until it returns a truthy value; AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


class RedisServer:
    """A private redis-server in a temp dir (AOF on), restartable with its data."""

    def __init__(self, workdir: Path, *, appendonly: bool = True) -> None:
        self.dir, self.port = workdir, free_port()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.args = ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                     "--dir", str(self.dir), "--save", "", "--maxmemory-policy", "noeviction"]
        if appendonly:
            self.args += ["--appendonly", "yes", "--appendfsync", "always"]
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        log = (self.dir / "redis.log").open("ab")
        self.proc = subprocess.Popen(self.args, stdout=log, stderr=log)
        client = redis.Redis(port=self.port)
        wait_for(lambda: _pings(client), READY_TIMEOUT_S, what="redis-server")

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(30)


def _pings(client: redis.Redis) -> bool:
    try:
        return bool(client.ping())
    except redis.RedisError:
        return False


def shared_redis_url(fallback_dir: Path) -> tuple[str, RedisServer | None]:
    """The machine's Redis at 127.0.0.1:6379 (DB 11); a private server when it is absent."""
    if _pings(redis.Redis(*SHARED_REDIS, socket_connect_timeout=1)):
        return f"redis://{SHARED_REDIS[0]}:{SHARED_REDIS[1]}/{TEST_REDIS_DB}", None
    server = RedisServer(fallback_dir, appendonly=False)
    server.start()
    return server.url, server


def delete_prefix(url: str, prefix: str) -> None:
    client = redis.Redis.from_url(url)
    keys = list(client.scan_iter(match=f"{prefix}*", count=1000))
    if keys:
        client.delete(*keys)


def settings_kwargs(data_dir: Path, redis_url: str | None, **overrides: Any) -> dict[str, Any]:
    """Settings fields of one test deployment (unique key prefix and queue name; request
    rate limits far above what polling tests send, unless a test sets its own)."""
    tag = "ardt" + secrets.token_hex(4)
    return {"data_dir": data_dir, "redis_url": redis_url, "key_prefix": tag, "queue": tag,
            "sweep_interval_s": 3600.0, "rate_limit_per_s": 10_000.0, "rate_limit_burst": 10_000,
            **overrides}


def env_of(kwargs: dict[str, Any]) -> dict[str, str]:
    """The AUTORAGDOLL_* environment equal to Settings(**kwargs)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AUTORAGDOLL_")}
    for key, value in kwargs.items():
        if value is None:
            continue
        text = json.dumps(value) if isinstance(value, list) else str(value)
        env[f"AUTORAGDOLL_{key.upper()}"] = text
    env["PYTHONPATH"] = str(code_snapshot()) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Worker:
    """``celery -A autoragdoll.worker.celery_app worker --pool=prefork`` as a subprocess."""

    def __init__(self, kwargs: dict[str, Any], log_path: Path, concurrency: int = 1,
                 command: list[str] | None = None) -> None:
        self.kwargs, self.log_path, self.concurrency = kwargs, log_path, concurrency
        self.command = command
        self.proc: subprocess.Popen[bytes] | None = None
        self._log_start = 0

    def start(self) -> Worker:
        """Launch the worker and wait until it is ready."""
        return self.launch().wait_ready()

    def launch(self) -> Worker:
        """Start the worker process without waiting (several start side by side, then
        ``wait_ready`` on each)."""
        cmd = self.command or [
            sys.executable, "-m", "celery", "-A", "autoragdoll.worker.celery_app", "worker",
            "--pool=prefork", f"--concurrency={self.concurrency}", "-Q", self.kwargs["queue"],
            "--without-mingle", "--without-gossip", "--without-heartbeat", "--loglevel=INFO",
            "--hostname", f"{self.kwargs['queue']}-{secrets.token_hex(3)}@%h"]
        self._log_start = self.log_path.stat().st_size if self.log_path.exists() else 0
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(cmd, cwd=code_snapshot(), env=env_of(self.kwargs), stdout=log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        return self

    def wait_ready(self) -> Worker:
        """Wait for the launched worker's "ready." line (AssertionError if it exits first)."""
        start = self._log_start

        def ready() -> bool:
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"worker exited early:\n{self.log()}")
            return " ready." in self.log_path.read_text(errors="replace")[start:]

        wait_for(ready, READY_TIMEOUT_S, interval=0.1, what="celery worker ready")
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, *, graceful: bool = True) -> None:
        """Warm shutdown (SIGTERM, ~3 s), or kill the worker and its pool at once when
        nothing it holds matters any more (a test's own Redis prefix, deleted next)."""
        if self.proc and self.proc.poll() is None:
            if not graceful:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
                return
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


class ApiServer:
    """``uvicorn --factory autoragdoll.service.app:app_factory`` (or any command) as a subprocess."""

    def __init__(self, kwargs: dict[str, Any], log_path: Path,
                 command: list[str] | None = None) -> None:
        self.port = free_port()
        self.kwargs = {**kwargs, "port": self.port}
        self.log_path = log_path
        self.command = command or [sys.executable, "-m", "uvicorn", "--factory",
                                   "autoragdoll.service.app:app_factory", "--host", "127.0.0.1",
                                   "--port", str(self.port), "--log-level", "warning"]
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> ApiServer:
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(self.command, cwd=code_snapshot(), env=env_of(self.kwargs),
                                     stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

        def up() -> bool:
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"API exited early:\n{self.log_path.read_text()}")
            try:
                return httpx.get(self.url + "/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, READY_TIMEOUT_S, interval=0.1, what="API /healthz")
        return self

    def stop(self, *, graceful: bool = True) -> None:
        """SIGTERM to the process group (graceful shutdown; ``serve`` also stops its worker
        warm), or SIGKILL it at once when nothing it holds matters any more (a fixture's
        teardown: its Redis prefix and data dir are discarded next)."""
        if self.proc and self.proc.poll() is None:
            if not graceful:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
                return
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(40)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


def sample_bytes(kind: str = "humanoid", *, segments: int = 12, file_type: str = "obj") -> bytes:
    """A procedural sample figure exported as upload bytes."""
    data = samples.make(kind, segments=segments).mesh.export(file_type=file_type)
    return data.encode() if isinstance(data, str) else bytes(data)


SLOW_SEGMENTS = 160  # ~194k vertices: seconds of CPU, about a GB of memory
SLOWER_SEGMENTS = 240  # ~426k vertices: rigged as they are (work_vertices 0), 5+ s of CPU


@functools.cache
def slow_mesh(segments: int = SLOW_SEGMENTS) -> bytes:
    """A humanoid big enough to pass a small time, CPU or memory limit (OBJ bytes)."""
    return sample_bytes("humanoid", segments=segments)


def submit(client: Any, data: bytes, filename: str = "figure.obj",
           options: dict[str, Any] | None = None) -> Any:
    form = {"options": json.dumps(options)} if options is not None else {}
    return client.post("/v1/jobs", files={"file": (filename, data)}, data=form)


def wait_status(client: Any, job_id: str, statuses: set[str], timeout: float = JOB_TIMEOUT_S,
                interval: float = 0.05) -> dict[str, Any]:
    """Poll GET /v1/jobs/{id} until its status is in ``statuses``; returns the job JSON."""

    def check() -> dict[str, Any] | None:
        job = client.get(f"/v1/jobs/{job_id}").json()
        return job if job.get("status") in statuses else None

    return wait_for(check, timeout, interval, what=f"job {job_id} to reach {sorted(statuses)}")


FINAL = {"succeeded", "failed", "canceled"}


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def redis_session(tmp: Path) -> Iterator[str]:
    """Generator behind the session ``redis_url`` fixtures: the test Redis URL, and a
    private server stopped afterwards when the shared one was absent."""
    url, server = shared_redis_url(tmp)
    yield url
    if server is not None:
        server.stop()


def prefixed_kwargs(data_dir: Path, redis_url: str, **overrides: Any) -> Iterator[dict[str, Any]]:
    """Generator behind per-test deployments: settings with a fresh prefix, keys deleted after."""
    kwargs = settings_kwargs(data_dir, redis_url, **overrides)
    yield kwargs
    delete_prefix(redis_url, kwargs["key_prefix"])


class Deployment:
    """A running API + worker pair (subprocesses) sharing one Redis prefix."""

    def __init__(self, kwargs: dict[str, Any], api: ApiServer, worker: Worker) -> None:
        self.kwargs, self.api, self.worker = kwargs, api, worker
        self.http = httpx.Client(base_url=api.url, timeout=60)

    @property
    def settings(self) -> Settings:
        return Settings(**self.kwargs)


class Stack:
    """One deployment: settings, an in-process API client, the store, storage and worker."""

    def __init__(self, kwargs: dict[str, Any], tmp: Path) -> None:
        self.kwargs, self.tmp = kwargs, tmp
        self.settings = Settings(**kwargs)
        self.store: JobStore = open_store(self.settings)
        self.storage: Storage = open_storage(self.settings)
        self.worker = Worker(kwargs, tmp / "worker.log")
        self._client = TestClient(create_app(self.settings))
        self.http = self._client.__enter__()

    def close(self) -> None:
        """End the deployment once its test is done (its keys and files are discarded)."""
        self._client.__exit__(None, None, None)
        self.worker.stop(graceful=False)


def record(stack: Any, job_id: str) -> JobRecord:
    """The record of ``job_id`` in ``stack.store`` (which must hold it)."""
    job = stack.store.get(job_id)
    assert job is not None
    return job


def pool_pid(job: JobRecord) -> int:
    """The pid of the pool process that claimed ``job`` (its worker id ends in ``:pid``)."""
    return int(job.worker.rsplit(":", 1)[1])
