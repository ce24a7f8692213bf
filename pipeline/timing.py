"""Stage timer used only by the orchestrator; stages never know they are timed.

Each finished stage is logged (logger ``autoragdoll.pipeline``, INFO) with ``stage`` and
``duration_s`` fields; a stage that raised is logged with its error.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

# progress(stage, index, total, fraction=0.0): before each stage with fraction 0, and from
# within long stages with the finished share of the stage; it may raise to stop the run.
ProgressHook = Callable[..., None]
log = logging.getLogger("autoragdoll.pipeline")


class StageTimer:
    """Collects wall-clock seconds per named stage, in run order.

    ``clock`` is the time source (a benchmark on a shared machine may set it to
    ``time.process_time`` to count the process's own CPU seconds instead).
    """

    clock: Callable[[], float] = time.perf_counter

    def __init__(self, on_stage: ProgressHook | None = None, total: int = 0):
        self.stages: dict[str, float] = {}
        self._on_stage = on_stage
        self._total = total

    @property
    def total_stages(self) -> int:
        """The stage count the progress hook is told."""
        return self._total

    def expect(self, total: int) -> None:
        """Tell the progress hook of ``total`` stages from now on (one more became needed)."""
        self._total = total

    @contextmanager
    def stage(self, name: str) -> Iterator[Callable[[float], None]]:
        """Time the block as stage ``name``; call the progress hook first (it may raise).

        Yields the stage's reporter: ``report(fraction)`` forwards the finished share of the
        stage to the hook (a no-op without one).
        """
        index = len(self.stages) if name not in self.stages else list(self.stages).index(name)
        hook = self._on_stage
        if hook is not None:
            hook(name, index, self._total)

        def report(fraction: float) -> None:
            if hook is not None:
                hook(name, index, self._total, min(max(float(fraction), 0.0), 1.0))

        clock = type(self).clock
        start = clock()
        try:
            yield report
        except BaseException as exc:
            elapsed = clock() - start
            self.stages[name] = self.stages.get(name, 0.0) + elapsed
            log.info("stage %s stopped after %.3f s: %s", name, elapsed, type(exc).__name__,
                     extra={"stage": name, "duration_s": round(elapsed, 6),
                            "error": type(exc).__name__})
            raise
        elapsed = clock() - start
        self.stages[name] = self.stages.get(name, 0.0) + elapsed
        log.info("stage %s done in %.3f s", name, elapsed,
                 extra={"stage": name, "duration_s": round(elapsed, 6)})

    @property
    def total(self) -> float:
        return float(sum(self.stages.values()))
