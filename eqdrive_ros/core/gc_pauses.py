"""The garbage collector's pauses in a long-running process (ROS-free).

CPython's cyclic collector holds the GIL -- every thread of the node waits -- while it
traverses the objects of the generation it collects. A full (generation 2) collection
traverses every object alive: in the predictor after start-up that is ~200,000 objects of
torch, rclpy, numpy and the model, 60-140 ms on a 2-core machine, longer than a 10 Hz
cycle. They are long-lived and none is garbage, so :class:`CollectorFreeze` moves them
into the permanent generation once the node has started (``gc.freeze``): later
collections traverse only what the cycles made since. Reference counting still frees a
frozen object the moment its last reference goes; only reference cycles among frozen
objects wait for :meth:`CollectorFreeze.release` (``gc.unfreeze``), which the node calls
when it drops its model.

:class:`PauseMonitor` measures what the collector costs (``gc.callbacks``): collections
per generation and the longest pause since it was last read, for ``/diagnostics``.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass
from typing import Callable

GENERATIONS = 3


@dataclass(frozen=True)
class PauseStats:
    """The collector since start (``collections``) and since the last read (``max_ms``)."""

    collections: tuple[int, ...]  # [GENERATIONS] collections of each generation since install
    max_ms: float  # the longest pause of any generation since the previous read (0: none)
    max_generation: int  # the generation of that pause (-1: none)


class PauseMonitor:
    """Times every collection through ``gc.callbacks``. No lock: the collector may run in
    any thread, also in one that is reading the monitor (a lock there would deadlock), and
    the callback runs with the GIL held; a read races with at most one collection's max."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self._clock = clock
        self._started: float | None = None
        self._collections = [0] * GENERATIONS
        self._window = (0.0, -1)  # (max pause ms, its generation) since the last take()
        self.installed = False

    def install(self) -> "PauseMonitor":
        """Start counting (from zero) and timing; idempotent while installed."""
        if not self.installed:
            self._started = None
            self._collections = [0] * GENERATIONS
            self._window = (0.0, -1)
            gc.callbacks.append(self._on_collect)
            self.installed = True
        return self

    def remove(self) -> None:
        if self.installed:
            gc.callbacks.remove(self._on_collect)
            self.installed = False

    def _on_collect(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = self._clock()
            return
        if self._started is None:  # installed during a collection
            return
        ms = (self._clock() - self._started) * 1e3
        self._started = None
        gen = int(info.get("generation", 0))
        self._collections[gen] += 1
        if ms > self._window[0]:
            self._window = (ms, gen)

    def take(self) -> PauseStats:
        """The figures, and a new window for the longest pause."""
        window, self._window = self._window, (0.0, -1)
        return PauseStats(tuple(self._collections), window[0], window[1])


class CollectorFreeze:
    """``gc.freeze()`` of everything alive at :meth:`freeze` (after start-up), undone by
    :meth:`release`. Process-wide like the collector itself; idempotent."""

    def __init__(self) -> None:
        self.frozen_objects = 0  # what freeze() moved (gc.get_freeze_count() then)
        self.active = False

    def freeze(self) -> int:
        """Collect once (nothing that is garbage now gets frozen), then freeze. Returns the
        objects the permanent generation holds."""
        if not self.active:
            gc.collect()
            gc.freeze()
            self.active = True
            self.frozen_objects = gc.get_freeze_count()
        return self.frozen_objects

    def release(self) -> None:
        """Back into the collected generations (the next full collection sees them)."""
        if self.active:
            gc.unfreeze()
            self.active = False
