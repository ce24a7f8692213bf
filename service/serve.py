"""``autoragdoll serve`` (API plus a real Celery worker), ``autoragdoll worker`` (a worker
alone) and ``autoragdoll submit`` (bulk).

``serve`` with no ``AUTORAGDOLL_REDIS_URL`` is the embedded mode: the queue is kombu's
SQLAlchemy transport on ``DATA/broker.sqlite`` and the job store ``DATA/jobs.sqlite``.
``python -m autoragdoll.service.serve ...`` runs the same commands without the console script.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from autoragdoll.service import logs
from autoragdoll.service.cli import DefaultsFormatter
from autoragdoll.service.settings import SERVE_PID_ENV, Settings

log = logging.getLogger("autoragdoll.serve")
WORKER_STOP_TIMEOUT_S = 30.0
WORKER_RESTART_PAUSE_S = 1.0
WORKER_RESTART_MAX_PAUSE_S = 10.0
# A worker that ran at least this long before exiting is restarted after the shortest pause.
WORKER_STABLE_S = 30.0


def add_serve_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``serve`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "serve", help="run the REST API and a queue worker",
        description="Run the REST API and a queue worker. The API documentation is served at "
                    "http://HOST:PORT/docs (OpenAPI at /openapi.json).",
        formatter_class=DefaultsFormatter)
    p.add_argument("--host", help="bind address (AUTORAGDOLL_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (AUTORAGDOLL_PORT, default 8000)")
    p.add_argument("--data-dir", type=Path, help="data directory (AUTORAGDOLL_DATA_DIR)")
    p.add_argument("--workers", type=int, help="worker pool processes (AUTORAGDOLL_WORKER_CONCURRENCY)")
    p.add_argument("--no-worker", action="store_true",
                   help="API only (workers run elsewhere, sharing Redis)")
    p.set_defaults(func=cmd_serve)
    return p


def add_worker_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``worker`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "worker", help="run a queue worker only (no API), e.g. on another machine",
        description="A Celery worker on AUTORAGDOLL_REDIS_URL's queue. With "
                    "AUTORAGDOLL_ARTIFACT_STORE=s3://... it needs no shared disk: inputs come "
                    "from the store and artifacts go there.")
    p.add_argument("--data-dir", type=Path, help="data directory (AUTORAGDOLL_DATA_DIR)")
    p.add_argument("--workers", type=int, help="worker pool processes (AUTORAGDOLL_WORKER_CONCURRENCY)")
    p.set_defaults(func=cmd_worker)
    return p


def cmd_worker(args: argparse.Namespace) -> int:
    """Replace this process with the Celery worker (signals go straight to Celery)."""
    settings = _apply_overrides(args)
    if settings.embedded:
        log.warning("no AUTORAGDOLL_REDIS_URL: this worker serves the SQLite queue in %s only",
                    settings.data_dir)
    command = worker_command(settings)
    sys.stdout.flush()
    os.execv(command[0], command)
    return 0  # not reached


def add_submit_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``submit`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "submit", help="submit many meshes to a server and download results",
        description="Submit many meshes to an autoragdoll server and download the results.",
        formatter_class=DefaultsFormatter)
    p.add_argument("files", nargs="+", type=Path, help="mesh files")
    p.add_argument("--server", default="http://127.0.0.1:8000", metavar="URL",
                   help="service base URL")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (DIR/<stem>/...)")
    p.add_argument("--concurrency", type=int, default=4, metavar="N",
                   help="parallel submissions")
    p.add_argument("--wait", action="store_true", help="wait for the jobs and download artifacts")
    p.add_argument("--options", metavar="JSON",
                   help="pipeline options as a JSON object, for every file")
    p.add_argument("--api-key", default=os.environ.get("AUTORAGDOLL_API_KEY"), metavar="KEY",
                   help="API key (default: the AUTORAGDOLL_API_KEY environment variable)")
    p.set_defaults(func=cmd_submit)
    return p


def cmd_submit(args: argparse.Namespace) -> int:
    """Run the bulk client; exit status 1 when any file failed."""
    from autoragdoll.service.cli import options_json
    from autoragdoll.service.client import UNREACHABLE, run_bulk, summary_table

    options = options_json(args.options) if args.options else None
    outcomes = run_bulk(list(args.files), server=args.server, out=args.out,
                        concurrency=args.concurrency, wait=args.wait, options=options,
                        api_key=args.api_key)
    summary_table(outcomes)
    if any(o.detail.startswith(UNREACHABLE) for o in outcomes):
        print(f"autoragdoll: error: {UNREACHABLE} {args.server}; start it with `autoragdoll "
              "serve` or pass --server URL", file=sys.stderr)
    return 0 if all(o.ok for o in outcomes) else 1


def _apply_overrides(args: argparse.Namespace) -> Settings:
    """Command-line values win over the environment; exported so the worker inherits them."""
    for flag, env in (("host", "HOST"), ("port", "PORT"), ("data_dir", "DATA_DIR"),
                      ("workers", "WORKER_CONCURRENCY")):
        value = getattr(args, flag, None)
        if value is not None:
            os.environ[f"AUTORAGDOLL_{env}"] = str(value)
    return Settings()


def worker_command(settings: Settings) -> list[str]:
    """The Celery worker command line ``serve`` runs."""
    return [sys.executable, "-m", "celery", "-A", "autoragdoll.worker.celery_app", "worker",
            "--pool=prefork", f"--concurrency={settings.worker_concurrency}",
            "-Q", settings.queue, "--without-mingle", "--without-gossip", "--without-heartbeat",
            f"--loglevel={settings.log_level}", "--hostname", f"autoragdoll-{os.getpid()}@%h"]


class WorkerSupervisor:
    """Runs the worker subprocess and restarts it whenever it dies while the API is up.

    The worker dies with this process (``AUTORAGDOLL_SERVE_PID``, see
    :mod:`autoragdoll.worker.lifeline`). Nothing that fails here (a full disk while
    re-enqueuing orphans, a worker that cannot start) ends the supervisor: it logs, waits
    (longer after each quick failure, up to WORKER_RESTART_MAX_PAUSE_S) and tries again."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="worker-supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        pause = WORKER_RESTART_PAUSE_S
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                code = self._run_once()
            except Exception:  # never let the supervisor die: log and retry
                log.exception("worker supervisor: starting the worker failed")
                code = None
            if self._stop.is_set():
                return
            self.restarts += 1
            quick = time.monotonic() - started < WORKER_STABLE_S
            pause = min(pause * 2, WORKER_RESTART_MAX_PAUSE_S) if quick else WORKER_RESTART_PAUSE_S
            log.error("worker exited with %s; restarting in %.0f s", code, pause)
            self._stop.wait(pause)

    def _run_once(self) -> int:
        if self.settings.embedded:
            try:
                requeue_orphans(self.settings)
            except Exception:  # e.g. "database or disk is full": start the worker anyway
                log.exception("re-enqueuing orphaned jobs failed; starting the worker anyway")
        env = {**os.environ, SERVE_PID_ENV: str(os.getpid())}
        self.proc = subprocess.Popen(worker_command(self.settings), env=env)
        return self.proc.wait()

    def check(self) -> None:
        """Raise unless the worker process is running (for /readyz)."""
        if self.proc is None or self.proc.poll() is not None:
            code = None if self.proc is None else self.proc.returncode
            raise RuntimeError(f"the worker is not running (last exit status {code}; "
                               f"{self.restarts} restart(s))")

    def stop(self) -> None:
        self._stop.set()
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # warm shutdown: unacked tasks are restored
            try:
                self.proc.wait(WORKER_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def requeue_orphans(settings: Settings) -> list[str]:
    """Embedded mode, before the (only) worker starts: enqueue every unfinished job that
    has no visible message in the SQLite broker, i.e. one a killed worker had taken."""
    from autoragdoll.service.jobstore import UNFINISHED, open_store
    from autoragdoll.service.queue import JobQueue

    store = open_store(settings)
    pending = _queued_job_ids(settings)
    orphans = [j.id for status in UNFINISHED
               for j in store.list(status=status, cursor=None, limit=100_000)
               if j.id not in pending]
    queue = JobQueue(settings)
    for job_id in orphans:
        queue.enqueue(job_id)
    if orphans:
        log.warning("re-enqueued %d job(s) a stopped worker had taken", len(orphans))
    return orphans


def _queued_job_ids(settings: Settings) -> set[str]:
    """Job ids of the visible (not yet delivered) messages of the SQLite broker."""
    db = settings.data_dir / "broker.sqlite"
    if not db.is_file():
        return set()
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT payload FROM kombu_message WHERE visible = 1").fetchall()
    except sqlite3.OperationalError:  # no table yet: nothing was ever enqueued
        return set()
    finally:
        con.close()
    ids = set()
    for (payload,) in rows:
        message = json.loads(payload)
        body = message["body"]
        if message.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        if args:
            ids.add(str(args[0]))
    return ids


def _refuse_unprotected(settings: Settings) -> None:
    """Exit with the reason before starting anything when a non-loopback bind has no key."""
    from autoragdoll.service.api.auth import refuse_unprotected_start
    from autoragdoll.service.tenants import open_access_store

    refuse_unprotected_start(settings, open_access_store(settings))


def cmd_serve(args: argparse.Namespace) -> int:
    """Start the worker (unless --no-worker) and serve the API until interrupted."""
    import uvicorn

    from autoragdoll.service.app import create_app

    settings = _apply_overrides(args)
    _refuse_unprotected(settings)
    logs.configure(settings.log_level, settings.log_format)
    mode = f"embedded (SQLite in {settings.data_dir})" if settings.embedded else "Redis"
    log.info("autoragdoll serve: %s mode on http://%s:%d", mode, settings.host, settings.port)
    supervisor = None if args.no_worker else WorkerSupervisor(settings)
    app = create_app(settings)
    if supervisor:
        app.state.worker_check = supervisor.check
        supervisor.start()
        # uvicorn re-raises SIGTERM after its graceful shutdown, once it has put this handler
        # back: stop the worker (warm shutdown) before the process ends.
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    try:
        uvicorn.run(app, host=settings.host, port=settings.port, log_config=None)
    finally:
        if supervisor:
            supervisor.stop()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m autoragdoll.service.serve serve|submit ...``."""
    parser = argparse.ArgumentParser(prog="autoragdoll")
    sub = parser.add_subparsers(dest="command", required=True)
    add_serve_parser(sub)
    add_worker_parser(sub)
    add_submit_parser(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
