"""CycleWorker: one cycle at a time on its own thread; requests coalesce; scheduled
requests run when due; a failing cycle is counted, never fatal."""

from __future__ import annotations

import threading
import time

from eqdrive_ros.core.cycle_worker import CycleWorker

WAIT_S = 5.0


def _wait(cond, timeout: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.002)
    return cond()


def test_requests_during_a_cycle_merge_into_one_run_after_it() -> None:
    release = threading.Event()
    runs: list[frozenset[str]] = []

    def cycle(reasons: frozenset[str]) -> None:
        runs.append(reasons)
        if len(runs) == 1:
            release.wait(WAIT_S)

    worker = CycleWorker(cycle)
    try:
        worker.request("timer")
        assert _wait(lambda: worker.running()[0] == {"timer"})
        for _ in range(50):  # a burst of requests while the first cycle runs
            worker.request("input")
        worker.request("timer")
        assert worker.running()[1] > 0
        release.set()
        assert _wait(lambda: worker.runs == 2)
        time.sleep(0.05)
        assert runs == [frozenset({"timer"}), frozenset({"input", "timer"})]  # one merged run, no queue
    finally:
        worker.stop()


def test_scheduled_request_runs_when_due_and_the_earliest_time_wins() -> None:
    times: list[float] = []
    worker = CycleWorker(lambda reasons: times.append(time.monotonic()))
    try:
        start = time.monotonic()
        worker.request("input", at=start + 0.3)
        worker.request("input", at=start + 0.1)  # earlier: replaces the later one
        assert _wait(lambda: len(times) == 1)
        assert 0.1 <= times[0] - start < 0.3
        time.sleep(0.35)
        assert len(times) == 1  # the later time was merged into the earlier run
        worker.request("input", at=start - 1.0)  # in the past: now
        assert _wait(lambda: len(times) == 2)
    finally:
        worker.stop()


def test_a_failing_cycle_is_counted_and_the_worker_goes_on() -> None:
    calls = []

    def cycle(reasons: frozenset[str]) -> None:
        calls.append(reasons)
        if len(calls) == 1:
            raise RuntimeError("boom")

    worker = CycleWorker(cycle)
    try:
        worker.request("timer")
        assert _wait(lambda: worker.runs == 1)
        worker.request("timer")
        assert _wait(lambda: worker.runs == 2)
        assert worker.errors == 1 and len(calls) == 2
    finally:
        worker.stop()
    assert not worker._thread.is_alive()
