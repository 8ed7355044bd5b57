"""CycleWorker: the prediction cycle on a thread of its own.

The node's executor thread takes the input messages and fires the timer; the cycle
(scene building, the model forward, encoding, publishing) runs here, so inputs keep
flowing while torch computes (torch releases the GIL) and a long cycle never delays a
timer callback behind it. One cycle runs at a time. Requests made while a cycle runs are
merged into one that runs right after it (never a queue of stale cycles); a request can
also be scheduled for later (a step that becomes complete then). ROS-free.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable

LOG = logging.getLogger(__name__)

STOP_TIMEOUT_S = 5.0


class CycleWorker:
    """Runs ``cycle(reasons)`` on a daemon thread whenever a request is due.

    ``reasons`` is the set of request reasons merged into that run (e.g. ``{"timer"}``,
    ``{"input"}``). An exception in a cycle is logged and counted, never fatal.
    """

    def __init__(self, cycle: Callable[[frozenset[str]], None], name: str = "eqdrive-cycle") -> None:
        self._cycle = cycle
        self._cond = threading.Condition()
        self._reasons: set[str] = set()
        self._scheduled: dict[str, float] = {}  # reason -> monotonic time it is due
        self._running: frozenset[str] = frozenset()
        self._running_since: float | None = None
        self._stopping = False
        self.runs = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def request(self, reason: str, at: float | None = None) -> None:
        """Run a cycle for ``reason`` now, or at monotonic time ``at`` (the earliest
        pending time per reason is kept)."""
        with self._cond:
            if at is None or at <= time.monotonic():
                self._reasons.add(reason)
            else:
                self._scheduled[reason] = min(at, self._scheduled.get(reason, math.inf))
            self._cond.notify()

    def running(self) -> tuple[frozenset[str], float]:
        """The reasons of the cycle running now and for how long it has run (s);
        (empty, 0.0) when idle."""
        since = self._running_since
        if since is None:
            return frozenset(), 0.0
        return self._running, time.monotonic() - since

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    def _next(self) -> frozenset[str] | None:
        """Wait for due requests; None when stopping."""
        with self._cond:
            while True:
                if self._stopping:
                    return None
                now = time.monotonic()
                for reason, at in list(self._scheduled.items()):
                    if at <= now:
                        self._reasons.add(reason)
                        del self._scheduled[reason]
                if self._reasons:
                    reasons, self._reasons = frozenset(self._reasons), set()
                    self._running, self._running_since = reasons, now
                    return reasons
                wait = min(self._scheduled.values(), default=math.inf) - now
                self._cond.wait(None if math.isinf(wait) else wait)

    def _loop(self) -> None:
        while (reasons := self._next()) is not None:
            try:
                self._cycle(reasons)
            except Exception:  # a cycle must never take the node down
                self.errors += 1
                LOG.exception("prediction cycle failed")
            finally:
                self.runs += 1
                self._running, self._running_since = frozenset(), None
