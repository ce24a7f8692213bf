"""Bulk client: submit many meshes to a server, wait, download artifacts into OUT/<stem>/.

Safe to rerun: ``OUT/manifest.json`` remembers each file's content hash, job id and the
hashes of the downloaded artifacts, so finished files are skipped and unfinished jobs are
polled instead of resubmitted. Each submission also carries an ``Idempotency-Key`` derived
from the file's path, content and options, so a rerun after a crash that lost the manifest
gets the job it already created instead of a second one. Answers 429 and 503 are retried
after their Retry-After.
"""

from __future__ import annotations

import hashlib
import json
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import httpx

from autoragdoll.service.atomic import write_atomic

MANIFEST_NAME = "manifest.json"
DEFAULT_POLL_S = 0.5
REQUEST_TIMEOUT_S = 120.0
# Submissions refused for a full queue or a rate limit are retried this many times.
MAX_BUSY_RETRIES = 100
MAX_RETRY_AFTER_S = 60.0
UNREACHABLE = "cannot connect to the server at"
FINAL = ("succeeded", "failed", "canceled")
BAR_WIDTH = 24


@dataclass(frozen=True, slots=True)
class Outcome:
    """What happened to one input file."""

    path: Path
    status: str  # succeeded | failed | canceled | submitted | skipped | error
    job_id: str = ""
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status in ("succeeded", "submitted", "skipped")


class Manifest:
    """``OUT/manifest.json``: input path -> {sha256, job, status, artifacts}; thread-safe."""

    def __init__(self, out: Path) -> None:
        self.path = out / MANIFEST_NAME
        self._lock = threading.Lock()
        self._data: dict[str, dict[str, Any]] = (
            json.loads(self.path.read_text()) if self.path.is_file() else {})

    def get(self, key: str) -> dict[str, Any]:
        with self._lock:
            return dict(self._data.get(key, {}))

    def put(self, key: str, entry: dict[str, Any]) -> None:
        with self._lock:
            self._data[key] = entry
            write_atomic(self.path, json.dumps(self._data, indent=2, sort_keys=True).encode())


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, total: int, stream: TextIO = sys.stderr) -> None:
        self.total, self.stream = total, stream
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def done(self, outcome: Outcome) -> None:
        with self._lock:
            self.counts[outcome.status] = self.counts.get(outcome.status, 0) + 1
            n = sum(self.counts.values())
            filled = BAR_WIDTH * n // max(1, self.total)
            parts = ", ".join(f"{v} {k}" for k, v in sorted(self.counts.items()))
            self.stream.write(f"\r[{'#' * filled}{'-' * (BAR_WIDTH - filled)}] "
                              f"{n}/{self.total} {parts}")
            if n == self.total:
                self.stream.write("\n")
            self.stream.flush()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def output_dirs(files: list[Path], out: Path) -> dict[Path, Path]:
    """OUT/<stem> per file; stems shared by several inputs get a path-hash suffix."""
    stems: dict[str, int] = {}
    for f in files:
        stems[f.stem] = stems.get(f.stem, 0) + 1
    return {f: out / (f.stem if stems[f.stem] == 1 else
                      f"{f.stem}_{_sha256(str(f.resolve()).encode())[:8]}") for f in files}


class BulkClient:
    """Submits, polls and downloads, one file per worker thread."""

    def __init__(self, server: str, out: Path, *, wait: bool, options: dict[str, Any] | None,
                 poll_s: float = DEFAULT_POLL_S, api_key: str | None = None) -> None:
        headers: dict[str, str] = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.server = server.rstrip("/")
        self.http = httpx.Client(base_url=self.server, timeout=REQUEST_TIMEOUT_S,
                                 headers=headers)
        self.out, self.wait, self.options, self.poll_s = out, wait, options, poll_s
        self.manifest = Manifest(out)

    def close(self) -> None:
        self.http.close()

    def process(self, path: Path, target: Path) -> Outcome:
        """Bring one file to its final state (or to submitted without --wait)."""
        try:
            return self._process(path, target)
        except httpx.TransportError as exc:
            return Outcome(path, "error", detail=f"{UNREACHABLE} {self.server}: {exc}")
        except (httpx.HTTPError, OSError, ValueError) as exc:
            return Outcome(path, "error", detail=f"{type(exc).__name__}: {exc}")

    def _process(self, path: Path, target: Path) -> Outcome:
        key, data = str(path.resolve()), path.read_bytes()
        sha = _sha256(data)
        entry = self.manifest.get(key)
        if entry.get("sha256") == sha and self._downloaded(entry, target):
            return Outcome(path, "skipped", entry.get("job", ""), "already downloaded")
        job = self._known_job(entry, sha)
        if job is None:
            job, failure = self._submit(path, data, idempotency_key(key, sha, self.options))
            if failure is not None:
                return failure
        self.manifest.put(key, {"sha256": sha, "job": job["id"], "status": job["status"]})
        if not self.wait:
            return Outcome(path, "submitted", job["id"])
        job = self._poll(job)
        if job["status"] != "succeeded":
            error = job.get("error") or {}
            detail = f"{error.get('code', '')}: {error.get('detail', '')}" if error else ""
            self.manifest.put(key, {"sha256": sha, "job": job["id"], "status": job["status"]})
            return Outcome(path, job["status"], job["id"], detail)
        hashes = self._download(job, target)
        self.manifest.put(key, {"sha256": sha, "job": job["id"], "status": "succeeded",
                                "dir": str(target), "artifacts": hashes})
        return Outcome(path, "succeeded", job["id"], f"{len(hashes)} artifacts")

    def _downloaded(self, entry: dict[str, Any], target: Path) -> bool:
        hashes = entry.get("artifacts") or {}
        return entry.get("status") == "succeeded" and bool(hashes) and all(
            (target / name).is_file() and _sha256((target / name).read_bytes()) == sha
            for name, sha in hashes.items())

    def _known_job(self, entry: dict[str, Any], sha: str) -> dict[str, Any] | None:
        """The unfinished (or succeeded, not yet downloaded) job of an earlier run."""
        if entry.get("sha256") != sha or not entry.get("job"):
            return None
        if entry.get("status") in ("failed", "canceled"):
            return None
        r = self.http.get(f"/v1/jobs/{entry['job']}")
        return r.json() if r.status_code == 200 else None

    def _submit(self, path: Path, data: bytes, key: str) -> tuple[dict[str, Any], Outcome | None]:
        form = {"options": json.dumps(self.options)} if self.options else {}
        for _ in range(MAX_BUSY_RETRIES):
            r = self.http.post("/v1/jobs", files={"file": (path.name, data)}, data=form,
                               headers={"Idempotency-Key": key})
            if r.status_code not in (409, 429, 503) or "retry-after" not in r.headers:
                break
            time.sleep(min(MAX_RETRY_AFTER_S, float(r.headers["retry-after"])))
        if r.status_code not in (200, 202):
            try:
                body = r.json()
                detail = f"{r.status_code} {body.get('type', '')}: {body.get('detail', '')}"
            except ValueError:
                detail = f"{r.status_code} {r.text[:200]}"
            return {}, Outcome(path, "failed", detail=detail)
        return r.json(), None

    def _poll(self, job: dict[str, Any]) -> dict[str, Any]:
        etag = None
        while job["status"] not in FINAL:
            headers: dict[str, str] = {"If-None-Match": etag} if etag else {}
            r = self.http.get(f"/v1/jobs/{job['id']}", headers=headers)
            if r.status_code == 200:
                job, etag = r.json(), r.headers.get("etag")
            elif r.status_code != 304:
                r.raise_for_status()
            if job["status"] not in FINAL:
                time.sleep(min(self.poll_s, float(r.headers.get("retry-after", self.poll_s))))
        return job

    def _download(self, job: dict[str, Any], target: Path) -> dict[str, str]:
        hashes: dict[str, str] = {}
        for art in job["artifacts"]:
            r = self.http.get(art["href"])
            r.raise_for_status()
            sha = _sha256(r.content)
            if f'"{sha}"' != art["etag"]:
                raise ValueError(f"{art['name']} of job {job['id']} failed its checksum")
            write_atomic(target / art["name"], r.content)
            hashes[art["name"]] = sha
        return hashes


def idempotency_key(path_key: str, sha: str, options: dict[str, Any] | None) -> str:
    """The Idempotency-Key of one file's submission: the same for the same file, content
    and options on every run."""
    seed = json.dumps([path_key, sha, options], sort_keys=True).encode()
    return "autoragdoll-submit-" + _sha256(seed)[:40]


def run_bulk(files: list[Path], *, server: str, out: Path, concurrency: int = 4,
             wait: bool = False, options: dict[str, Any] | None = None,
             poll_s: float = DEFAULT_POLL_S, stream: TextIO = sys.stderr,
             api_key: str | None = None) -> list[Outcome]:
    """Process every file with ``concurrency`` threads; outcomes in input order."""
    out.mkdir(parents=True, exist_ok=True)
    client = BulkClient(server, out, wait=wait, options=options, poll_s=poll_s, api_key=api_key)
    progress = Progress(len(files), stream)
    targets = output_dirs(files, out)

    def one(path: Path) -> Outcome:
        outcome = client.process(path, targets[path])
        progress.done(outcome)
        return outcome

    try:
        with ThreadPoolExecutor(max_workers=max(1, concurrency)) as pool:
            return list(pool.map(one, files))
    finally:
        client.close()


def summary_table(outcomes: list[Outcome], write: Callable[[str], Any] = print) -> None:
    """Print file | status | job | detail, then the totals."""
    rows = [("file", "status", "job", "detail")] + [
        (o.path.name, o.status, o.job_id, o.detail) for o in outcomes]
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for r in rows:
        write("  ".join(c.ljust(w) for c, w in zip(r[:3], widths, strict=True)) + "  " + r[3])
    bad = sum(not o.ok for o in outcomes)
    write(f"{len(outcomes)} file(s), {len(outcomes) - bad} ok, {bad} failed")
