"""The collector's pauses (core/gc_pauses.py): the monitor times real collections, and a
freeze takes the start-up objects out of the collector's traversal until released."""

from __future__ import annotations

import gc
import weakref

from eqdrive_ros.core.gc_pauses import GENERATIONS, CollectorFreeze, PauseMonitor


class _Node:
    """A container the collector tracks (a reference cycle when linked to itself)."""

    def __init__(self) -> None:
        self.other: object = None


def _tracked(obj: object) -> bool:
    return any(o is obj for o in gc.get_objects())


def test_monitor_counts_and_times_each_generation_and_resets_its_window() -> None:
    ticks = iter(float(i) for i in range(100))  # each clock read 1 s later: every pause 1000 ms
    was_enabled = gc.isenabled()
    gc.disable()  # no automatic collection between the two reads (each allocates)
    monitor = PauseMonitor(clock=lambda: next(ticks)).install()
    try:
        gc.collect(0)
        gc.collect(2)
        first = monitor.take()
        second = monitor.take()
    finally:
        monitor.remove()
        if was_enabled:
            gc.enable()
    assert len(first.collections) == GENERATIONS
    assert first.collections[0] >= 1 and first.collections[2] >= 1
    assert first.max_ms == 1000.0 and first.max_generation in (0, 2)
    assert second.collections == first.collections  # counts since install ...
    assert second.max_ms == 0.0 and second.max_generation == -1  # ... the longest pause per window
    assert monitor._on_collect not in gc.callbacks
    gc.collect(1)
    assert monitor.take().collections == first.collections  # removed: no longer counting
    monitor.install()  # installed again (a node configured again): counts since this install
    try:
        assert monitor.take().collections == (0,) * GENERATIONS
    finally:
        monitor.remove()


def test_freeze_hides_the_objects_alive_from_the_collector_until_released() -> None:
    alive = _Node()
    freeze = CollectorFreeze()
    try:
        assert freeze.freeze() == gc.get_freeze_count() > 0
        assert freeze.active and not _tracked(alive)
        later = _Node()  # made after the freeze: collected as usual
        assert _tracked(later)
        assert freeze.freeze() == freeze.frozen_objects  # idempotent
    finally:
        freeze.release()
    assert not freeze.active and gc.get_freeze_count() == 0 and _tracked(alive)


def test_a_frozen_reference_cycle_is_collected_once_released() -> None:
    cycle = _Node()
    cycle.other = cycle
    ref = weakref.ref(cycle)
    freeze = CollectorFreeze()
    freeze.freeze()
    try:
        del cycle
        gc.collect()
        assert ref() is not None  # frozen: the full collection does not see it
    finally:
        freeze.release()
    gc.collect()
    assert ref() is None
