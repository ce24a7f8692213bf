"""Processes that die with their parent: ``PR_SET_PDEATHSIG`` on Linux.

``serve`` starts the Celery worker with ``AUTORAGDOLL_SERVE_PID`` set to its own pid; the
worker's main process, each of its pool processes, and each job's pipeline process ask the
kernel for SIGKILL when their parent goes, so a killed ``serve`` leaves nothing behind
that would keep taking jobs.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

from autoragdoll.service.settings import SERVE_PID_ENV

PR_SET_PDEATHSIG = 1
EXIT_ORPHANED = 1


def die_with_parent(parent: int, sig: int = signal.SIGKILL) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies; exit at once when
    the parent is no longer ``parent`` (it died before the request). Returns False where
    the platform has no such request (the process then outlives its parent)."""
    supported = sys.platform.startswith("linux")
    if supported:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            supported = False
    if os.getppid() != parent:
        os._exit(EXIT_ORPHANED)
    return supported


def die_with_serve() -> None:
    """In the worker's main process: die with the ``serve`` that started it, if any."""
    pid = os.environ.get(SERVE_PID_ENV, "")
    if pid.isdigit():
        die_with_parent(int(pid))
