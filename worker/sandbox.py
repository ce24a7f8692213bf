"""Run one pipeline in a forked child process under resource limits.

The calling (pool) process forks. The child caps its own address space (``RLIMIT_AS``) and
CPU time (``RLIMIT_CPU``) and its BLAS/OpenMP thread pools (threadpoolctl: a job's small
matrix products are slower, not faster, with a thread per core on a machine that runs other
jobs), dies with its parent (``PR_SET_PDEATHSIG``), runs the pipeline
and sends back progress, then either the artifacts or a typed error record, over a pipe.
The parent waits on the pipe, calls ``watch`` every ``poll_s`` (which may raise to stop the
run: cancel, superseded claim) and SIGKILLs the child on any exception, so a cancel is a
kill and nothing an input does to the child (memory, CPU, a crash in native code) takes the
parent down. The parent keeps every store and storage call; the child only computes.

Frames are length-prefixed JSON, with the artifacts' raw bytes following the result frame:
nothing the child sends is unpickled by the parent.
"""

from __future__ import annotations

import json
import logging
import math
import os
import resource
import select
import signal
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from threadpoolctl import threadpool_limits

from autoragdoll.pipeline.errors import PipelineError
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline
from autoragdoll.service.logs import current_job_id
from autoragdoll.service.problems import error_record, service_error
from autoragdoll.worker.lifeline import die_with_parent

log = logging.getLogger("autoragdoll.worker")
MIB = 1024 * 1024
_LEN = struct.Struct(">I")
READ_BYTES = 1 << 20
MAX_RESULT_BYTES = 1 << 32  # without a memory cap
# The kernel's hard CPU limit (SIGKILL) comes this long after the soft one (SIGXCPU, which
# the child turns into a typed error), for a child stuck in native code.
CPU_HARD_GRACE_S = 2
# The kernel checks RLIMIT_CPU on its ticks: a run it stopped shows at least this share.
CPU_ACCOUNTING_SHARE = 0.9
# Fractional progress is sent at most this often (stage boundaries always).
FRACTION_INTERVAL_S = 0.1
# A child that died in native code while its address space was this close to the cap is
# taken to have hit the memory limit.
NEAR_CAP_SHARE = 0.9
# Native code whose allocation failed at the cap may hang instead of raising or crashing
# (seen under RLIMIT_AS in the skinning stage: deadlocks, besides SIGSEGV and SIGABRT). A
# child near the cap that uses no CPU for STALL_S, or sends no progress for
# NO_PROGRESS_NEAR_CAP_S, is killed, and its run fails as past the memory limit.
STALL_S = 2.0
NO_PROGRESS_NEAR_CAP_S = 30.0
# Exit status of a child that hit the memory limit and could not even report it.
EXIT_MEMORY = 86
EXIT_REPORTED = 0
EXIT_UNREPORTED = 1
CHILD_RESET_SIGNALS = ("SIGTERM", "SIGINT", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2",
                       "SIGALRM", "SIGCHLD", "SIGPIPE")
_MEMORY_MARKERS = ("bad_alloc", "unable to allocate", "cannot allocate memory",
                   "out of memory", "can't start new thread", "memory allocation")


@dataclass(frozen=True, slots=True)
class Limits:
    """Per-run caps: address space in bytes (RLIMIT_AS), CPU seconds (RLIMIT_CPU) and the
    threads of each BLAS/OpenMP pool (None: the libraries' own default)."""

    memory_bytes: int | None = None
    cpu_s: float | None = None
    blas_threads: int | None = None


@dataclass(frozen=True, slots=True)
class Progress:
    """One progress report: ``fraction`` in [0, 1] of stage ``index`` of ``total``."""

    stage: str
    index: int
    total: int
    fraction: float = 0.0


@dataclass(frozen=True, slots=True)
class Usage:
    """What the child used: CPU seconds (user + system) and peak resident set in bytes."""

    cpu_s: float = 0.0
    peak_rss_bytes: int = 0
    peak_vm_bytes: int = 0

    def to_dict(self) -> dict[str, float | int]:
        return {"cpu_s": round(self.cpu_s, 3), "peak_rss_bytes": self.peak_rss_bytes,
                "peak_vm_bytes": self.peak_vm_bytes}


@dataclass(frozen=True, slots=True)
class ChildResult:
    """A succeeded run: artifact name -> bytes, the pipeline's timings, resource usage."""

    artifacts: dict[str, bytes]
    timings: dict[str, Any]
    usage: Usage


class ChildFailed(Exception):
    """The run ended without a result; ``record`` is the job's typed failure record."""

    def __init__(self, record: dict[str, Any], usage: Usage) -> None:
        super().__init__(record.get("detail", ""))
        self.record = record
        self.usage = usage


class CpuLimitExceeded(BaseException):
    """Raised in the child by SIGXCPU (a BaseException so no ``except Exception`` eats it)."""


def resource_limit_error(limit: str, detail: str, *, stage: str | None) -> dict[str, Any]:
    """Failure record of a run stopped by a resource cap; ``limit`` names it."""
    return {**service_error("resource-limit", detail, stage=stage), "limit": limit}


def memory_error(limits: Limits, stage: str | None) -> dict[str, Any]:
    cap = (limits.memory_bytes or 0) / MIB
    return resource_limit_error(
        "memory", f"the pipeline needed more memory than the limit of {cap:.0f} MiB "
        "(AUTORAGDOLL_MEMORY_LIMIT_MB)", stage=stage)


def cpu_error(limits: Limits, stage: str | None) -> dict[str, Any]:
    return resource_limit_error(
        "cpu_time", f"the pipeline used more than the CPU-time limit of {limits.cpu_s:g} s "
        "(AUTORAGDOLL_CPU_LIMIT_S)", stage=stage)


# ---------------------------------------------------------------------------- parent side


def run_isolated(
    data: bytes, file_type: str, options: PipelineOptions, *, limits: Limits,
    on_progress: Callable[[Progress], None], watch: Callable[[], None], poll_s: float,
    stage_delay_s: float = 0.0,
) -> ChildResult:
    """Run the pipeline on ``data`` in a child process; raise ChildFailed with the typed
    record when it fails. Exceptions from ``on_progress`` or ``watch`` (or a signal) kill
    the child and propagate."""
    read_fd, write_fd = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child never returns into the caller's code
        code = EXIT_UNREPORTED
        try:
            os.close(read_fd)
            code = _child_main(write_fd, parent, data, file_type, options, limits, stage_delay_s)
        finally:
            os._exit(code)
    os.close(write_fd)
    child = _Child(pid, read_fd, limits)
    try:
        return child.supervise(on_progress, watch, poll_s)
    finally:
        child.kill()
        os.close(read_fd)


class _Child:
    """The parent's handle on one child: reads its frames, samples its memory, reaps it."""

    def __init__(self, pid: int, fd: int, limits: Limits) -> None:
        self.pid, self.fd, self.limits = pid, fd, limits
        self.reader = _FrameReader()
        self.status: int | None = None
        self.rusage: Any = None
        self.peak_vm = 0
        self.stage: str | None = None
        now = time.monotonic()
        self.last_frame_at = now
        self.cpu_seen: tuple[float, float] = (-1.0, now)  # child CPU seconds, when it changed

    def supervise(self, on_progress: Callable[[Progress], None], watch: Callable[[], None],
                  poll_s: float) -> ChildResult:
        next_watch = time.monotonic()
        while True:
            timeout = max(0.0, next_watch - time.monotonic())
            readable, _, _ = select.select([self.fd], [], [], timeout)
            if readable:
                chunk = os.read(self.fd, READ_BYTES)
                if not chunk:
                    break
                if len(self.reader.buf) + len(chunk) > self._max_bytes():
                    self.kill()
                    raise ChildFailed(service_error(
                        "pipeline-crashed", f"the pipeline process sent more than "
                        f"{self._max_bytes() // MIB} MiB of results", stage=self.stage),
                        self.usage())
                self.last_frame_at = time.monotonic()
                for frame in self.reader.feed(chunk):
                    if frame.get("kind") == "progress":
                        progress = Progress(str(frame["stage"]), int(frame["index"]),
                                            int(frame["total"]), float(frame["fraction"]))
                        self.stage = progress.stage
                        on_progress(progress)
            if time.monotonic() >= next_watch:
                self._sample_memory()
                if self._stuck_at_cap():
                    self.kill()  # its death record: SIGKILL near the cap, past the memory limit
                    return self._outcome()
                watch()
                next_watch = time.monotonic() + poll_s
        self._reap()
        return self._outcome()

    def _stuck_at_cap(self) -> bool:
        """Near the memory cap, and using no CPU or sending nothing for a while."""
        cap = self.limits.memory_bytes
        if not cap or _vm_size_of(self.pid) < NEAR_CAP_SHARE * cap:
            return False
        now, cpu = time.monotonic(), _cpu_seconds(self.pid)
        if cpu != self.cpu_seen[0]:
            self.cpu_seen = (cpu, now)
        return (now - self.cpu_seen[1] >= STALL_S
                or now - self.last_frame_at >= NO_PROGRESS_NEAR_CAP_S)

    def _max_bytes(self) -> int:
        """Most result bytes the parent accepts: no more than the child could hold."""
        return self.limits.memory_bytes or MAX_RESULT_BYTES

    def _sample_memory(self) -> None:
        self.peak_vm = max(self.peak_vm, _vm_peak(self.pid))

    def _reap(self) -> None:
        _, self.status, self.rusage = os.wait4(self.pid, 0)

    def kill(self) -> None:
        """SIGKILL and reap the child unless it was reaped already."""
        if self.status is not None:
            return
        try:
            os.kill(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self._reap()

    def usage(self) -> Usage:
        ru = self.rusage
        if ru is None:
            return Usage(peak_vm_bytes=self.peak_vm)
        return Usage(cpu_s=ru.ru_utime + ru.ru_stime, peak_rss_bytes=int(ru.ru_maxrss) * 1024,
                     peak_vm_bytes=self.peak_vm)

    def _outcome(self) -> ChildResult:
        usage = self.usage()
        final = self.reader.final
        status = self.status or 0
        if final is not None and os.WIFEXITED(status) and os.WEXITSTATUS(status) == EXIT_REPORTED:
            if final["kind"] == "result":
                return ChildResult(self.reader.blobs(), dict(final["timings"]), usage)
            raise ChildFailed(dict(final["record"]), usage)
        raise ChildFailed(self._death_record(status, usage), usage)

    def _death_record(self, status: int, usage: Usage) -> dict[str, Any]:
        """Why a child that sent no final frame ended."""
        limits, stage = self.limits, self.stage
        if os.WIFEXITED(status):
            code = os.WEXITSTATUS(status)
            if code == EXIT_MEMORY:
                return memory_error(limits, stage)
            return service_error("pipeline-crashed",
                                 f"the pipeline process exited with status {code}", stage=stage)
        sig = os.WTERMSIG(status)
        if limits.cpu_s is not None and (sig == signal.SIGXCPU or (
                sig == signal.SIGKILL and usage.cpu_s >= CPU_ACCOUNTING_SHARE * limits.cpu_s)):
            return cpu_error(limits, stage)
        if limits.memory_bytes and usage.peak_vm_bytes >= NEAR_CAP_SHARE * limits.memory_bytes:
            return memory_error(limits, stage)
        return service_error("pipeline-crashed", "the pipeline process died with "
                             f"{signal.Signals(sig).name}", stage=stage)


class _FrameReader:
    """Incremental parser of the child's frames; the last one may carry raw blobs."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.final: dict[str, Any] | None = None
        self._blob_sizes: list[tuple[str, int]] = []

    def feed(self, chunk: bytes) -> list[dict[str, Any]]:
        """Frames completed by ``chunk`` (blob bytes after the final frame are kept)."""
        self.buf += chunk
        frames = []
        while self.final is None and len(self.buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self.buf)
            if len(self.buf) < _LEN.size + n:
                break
            frame = json.loads(bytes(self.buf[_LEN.size:_LEN.size + n]))
            del self.buf[:_LEN.size + n]
            if frame.get("kind") in ("result", "error"):
                self.final = frame
                self._blob_sizes = [(str(a), int(b)) for a, b in frame.get("artifacts", [])]
            frames.append(frame)
        return frames

    def blobs(self) -> dict[str, bytes]:
        """The result's artifacts; ChildFailed-worthy ValueError when bytes are missing."""
        out, pos = {}, 0
        view = memoryview(self.buf)
        for name, size in self._blob_sizes:
            if pos + size > len(self.buf):
                raise ValueError(f"child sent {len(self.buf)} artifact bytes, declared more")
            out[name] = bytes(view[pos:pos + size])
            pos += size
        return out


def _vm_size_of(pid: int) -> int:
    """Current address-space size of a live process in bytes (0 when unknown)."""
    try:
        with open(f"/proc/{pid}/statm", "rb") as fh:
            return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _cpu_seconds(pid: int) -> float:
    """User plus system CPU seconds of a live process, all its threads (-1 when unknown)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return -1.0


def _vm_peak(pid: int) -> int:
    """VmPeak of a live process in bytes (0 when unknown)."""
    try:
        with open(f"/proc/{pid}/status", "rb") as fh:
            for line in fh:
                if line.startswith(b"VmPeak:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


# ---------------------------------------------------------------------------- child side


def _child_main(fd: int, parent: int, data: bytes, file_type: str, options: PipelineOptions,
                limits: Limits, stage_delay_s: float) -> int:
    """Body of the child: limits, pipeline, one final frame; returns the exit status."""
    channel = _Channel(fd)
    die_with_parent(parent)
    _reset_signals()
    stage: list[str | None] = [None]
    try:
        _apply_limits(limits)
        if limits.blas_threads is not None:  # for the rest of the child's life
            threadpool_limits(limits=limits.blas_threads)
        hook = _progress_hook(channel, stage, stage_delay_s)
        result = run_pipeline(MeshSource(data, file_type), options, progress=hook)
        del data
        names = sorted(result.artifacts)
        channel.send({"kind": "result", "timings": result.timings,
                      "artifacts": [[n, len(result.artifacts[n])] for n in names]},
                     [result.artifacts[n] for n in names])
        return EXIT_REPORTED
    except MemoryError:
        return _report(channel, memory_error(limits, stage[0]), EXIT_MEMORY)
    except CpuLimitExceeded:
        return _report(channel, cpu_error(limits, stage[0]), EXIT_UNREPORTED)
    except PipelineError as exc:
        return _report(channel, error_record(exc, stage=stage[0]), EXIT_UNREPORTED)
    except BaseException as exc:  # every other failure still becomes a typed record
        if _looks_like_memory(exc, limits):
            return _report(channel, memory_error(limits, stage[0]), EXIT_MEMORY)
        # the record says only that the log has the details: the traceback goes there
        log.error("the pipeline failed with an internal error", exc_info=exc,
                  extra={"stage": stage[0], "error": "internal-error"})
        return _report(channel, error_record(exc, stage=stage[0], job_id=current_job_id()),
                       EXIT_UNREPORTED)


def _report(channel: _Channel, record: dict[str, Any], fallback: int) -> int:
    try:
        channel.send({"kind": "error", "record": record})
    except BaseException:  # out of memory even for that: the exit status says it
        return fallback
    return EXIT_REPORTED


def _looks_like_memory(exc: BaseException, limits: Limits) -> bool:
    """An allocation failure in native code (C++ bad_alloc, thread stacks, BLAS buffers)."""
    text = f"{type(exc).__name__}: {exc}".lower()
    if any(marker in text for marker in _MEMORY_MARKERS):
        return True
    cap = limits.memory_bytes
    return bool(cap) and _vm_peak(os.getpid()) >= NEAR_CAP_SHARE * (cap or 0)


class _Channel:
    """The child's end of the pipe: length-prefixed JSON frames, then raw blobs."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.last_fraction = 0.0

    def send(self, frame: dict[str, Any], blobs: Sequence[bytes] = ()) -> None:
        body = json.dumps(frame).encode()
        self._write(_LEN.pack(len(body)) + body)
        for blob in blobs:
            self._write(blob)

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view):]


def _progress_hook(channel: _Channel, stage: list[str | None], stage_delay_s: float
                   ) -> Callable[..., None]:
    """The orchestrator's hook: forward boundaries always, fractions at most every 0.1 s."""

    def hook(name: str, index: int, total: int, fraction: float = 0.0) -> None:
        now = time.monotonic()
        boundary = name != stage[0] or fraction == 0.0
        if not boundary and now - channel.last_fraction < FRACTION_INTERVAL_S:
            return
        if boundary and stage_delay_s:
            time.sleep(stage_delay_s)
        stage[0] = name
        channel.last_fraction = now
        fraction = min(1.0, max(0.0, float(fraction))) if math.isfinite(fraction) else 0.0
        channel.send({"kind": "progress", "stage": name, "index": index, "total": total,
                      "fraction": fraction})

    return hook


def _reset_signals() -> None:
    """Default dispositions (the pool process's handlers are not the child's), and
    SIGXCPU raising :class:`CpuLimitExceeded`."""
    for name in CHILD_RESET_SIGNALS:
        sig = getattr(signal, name, None)
        if sig is not None:
            signal.signal(sig, signal.SIG_DFL)

    def on_xcpu(_sig: int, _frame: Any) -> None:
        raise CpuLimitExceeded

    signal.signal(signal.SIGXCPU, on_xcpu)


def _apply_limits(limits: Limits) -> None:
    """Set RLIMIT_AS and RLIMIT_CPU (soft; the hard CPU limit a little later)."""
    if limits.memory_bytes:
        baseline = _vm_size()
        if baseline >= limits.memory_bytes:
            raise MemoryError(f"address space is already {baseline // MIB} MiB")
        resource.setrlimit(resource.RLIMIT_AS, (limits.memory_bytes, limits.memory_bytes))
    if limits.cpu_s:
        soft = max(1, math.ceil(limits.cpu_s))
        resource.setrlimit(resource.RLIMIT_CPU, (soft, soft + CPU_HARD_GRACE_S))


def _vm_size() -> int:
    """Current address-space size of this process in bytes."""
    try:
        with open("/proc/self/statm", "rb") as fh:
            return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return 0
