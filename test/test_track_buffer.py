"""TrackBuffer: validation by reason, bounded memory, expiry, resampling to the grid."""

from __future__ import annotations

import numpy as np
import pytest

from eqdrive_ros.core.track_buffer import (ROUNDING_SLACK_S, BufferConfig, Rejection, TrackBuffer, extrapolate_to_t0,
                                           resample, resample_many)

T0 = 1_700_000_000.0  # realistic epoch seconds
NS = 1_000_000_000


def ns(seconds_after_t0: float) -> int:
    return int(T0) * NS + round(seconds_after_t0 * NS)


def test_straight_track_resampled_on_grid() -> None:
    buf = TrackBuffer()
    for k in range(25):
        assert buf.add("car", ns(0.1 * k + 0.01), 1000.0 + 2.0 * k, 500.0) is None
    w = buf.window(ns(2.41))
    assert w.track_ids == ["car"]
    assert w.xy.shape == (1, 20, 2) and w.valid.all()
    # grid ends at t0 = T0+2.41 = observation 24; steps back 0.1 s each.
    np.testing.assert_allclose(w.xy[0, -1], [1048.0, 500.0], atol=1e-6)
    np.testing.assert_allclose(np.diff(w.xy[0, :, 0]), 2.0, atol=1e-6)


def test_interpolates_between_offgrid_observations() -> None:
    stamps = np.array([0.0, 0.2, 0.3])
    xy = np.array([[0.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    out, valid = resample(stamps, xy, np.array([0.1, 0.25, 0.5]), tolerance=0.1, max_gap=0.35)
    assert valid.tolist() == [True, True, False]
    np.testing.assert_allclose(out[0], [1.0, 0.0])
    np.testing.assert_allclose(out[1], [2.5, 0.5])


def test_gaps_are_masked_not_invented() -> None:
    buf = TrackBuffer()
    for k in list(range(0, 8)) + list(range(14, 20)):
        buf.add("a", ns(0.1 * k), float(k), 0.0)
    w = buf.window(ns(1.9))
    assert w.valid[0].tolist() == [True] * 8 + [False] * 6 + [True] * 6
    assert np.isnan(w.xy[0, 10]).all()


def test_rejections_counted_by_reason_and_buffer_unpoisoned() -> None:
    buf = TrackBuffer()
    assert buf.add("a", ns(0), 1.0, 2.0) is None
    assert buf.add("a", ns(0.1), float("nan"), 2.0) is Rejection.NON_FINITE
    assert buf.add("a", ns(0.1), 1.0, float("inf")) is Rejection.NON_FINITE
    assert buf.add("", ns(0.1), 1.0, 2.0) is Rejection.EMPTY_ID
    assert buf.add("   ", ns(0.1), 1.0, 2.0) is Rejection.EMPTY_ID
    assert buf.add("a", ns(0), 5.0, 5.0) is Rejection.DUPLICATE
    assert buf.add("a", ns(-0.05), 5.0, 5.0) is Rejection.OUT_OF_ORDER
    assert buf.add("b", ns(-10.0), 5.0, 5.0) is Rejection.STALE
    assert dict(buf.rejected) == {"non_finite": 2, "empty_id": 2, "duplicate": 1, "out_of_order": 1, "stale": 1}
    w = buf.window(ns(0))
    assert w.track_ids == ["a"]
    np.testing.assert_allclose(w.xy[0, -1], [1.0, 2.0])
    assert np.isfinite(w.xy[w.valid]).all()


def test_flood_of_track_ids_is_bounded() -> None:
    buf = TrackBuffer(BufferConfig(max_tracks=100))
    for i in range(10_000):
        buf.add(f"id{i}", ns(i * 1e-4), 0.0, 0.0)
    assert len(buf) == 100
    assert buf.evicted == 9_900
    assert buf.track_ids[-1] == "id9999"  # the most recent survive
    for tid in buf.track_ids:
        assert len(buf._tracks[tid].stamps) == 1


def test_history_per_track_is_bounded() -> None:
    buf = TrackBuffer(BufferConfig(max_observations=30))
    for k in range(1000):
        buf.add("a", ns(0.1 * k), float(k), 0.0)
    assert len(buf._tracks["a"].stamps) == 30


def test_expire_and_clear() -> None:
    buf = TrackBuffer()
    buf.add("old", ns(0), 0.0, 0.0)
    buf.add("new", ns(1.5), 0.0, 0.0)
    assert buf.expire(ns(2.5)) == 1
    assert buf.track_ids == ["new"]
    buf.clear()
    assert len(buf) == 0
    assert buf.add("x", ns(-100.0), 0.0, 0.0) is None  # after a clear, old stamps are fine again


def test_future_observations_are_not_used() -> None:
    buf = TrackBuffer()
    for k in range(30):
        buf.add("a", ns(0.1 * k), float(k), 0.0)
    w = buf.window(ns(1.9))
    np.testing.assert_allclose(w.xy[0, -1], [19.0, 0.0], atol=1e-9)


def test_bad_config_rejected() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        BufferConfig(timeout_s=0.0)


def test_resample_many_equals_one_track_at_a_time() -> None:
    """The vectorised window (rows padded with +inf) against each track on its own."""
    rng = np.random.default_rng(5)
    grid = 3.0 - 0.1 * np.arange(19, -1, -1)
    rows = []
    for _ in range(30):
        n = int(rng.integers(1, 40))
        stamps = np.sort(rng.choice(np.arange(0.0, 3.5, 0.05) + rng.normal(0, 0.01, 70), n, replace=False))
        rows.append((stamps, rng.normal(0, 100, (n, 2))))
    width = max(len(r[0]) for r in rows)
    stamps = np.full((len(rows), width), np.inf)
    xy = np.zeros((len(rows), width, 2))
    for i, (st, pts) in enumerate(rows):
        stamps[i, : len(st)], xy[i, : len(st)] = st, pts
    out, valid = resample_many(stamps, xy, grid, 0.05, 0.35)
    for i, (st, pts) in enumerate(rows):
        # reference: the scalar per-grid-time rule written out longhand
        for t, g in enumerate(grid):
            d = np.abs(st - g)
            assert valid[i, t] == (d.min() <= 0.05)
            if not valid[i, t]:
                assert np.isnan(out[i, t]).all()
                continue
            after = np.flatnonzero(st >= g)
            if len(after) and after[0] > 0 and 0 < st[after[0]] - st[after[0] - 1] <= 0.35:
                r, l = after[0], after[0] - 1
                w = (g - st[l]) / (st[r] - st[l])
                np.testing.assert_allclose(out[i, t], pts[l] * (1 - w) + pts[r] * w, atol=1e-9)
            else:
                np.testing.assert_allclose(out[i, t], pts[int(np.argmin(d))], atol=1e-9)


def test_window_reads_only_the_recent_observations_and_equals_resampling_all_of_them() -> None:
    """The window skips each history's observations older than the one bracketing its first
    grid step: the same result as resampling every observation, for tracks with long
    histories, irregular stamps, gaps, late starts and observations after t0."""
    rng = np.random.default_rng(3)
    cfg = BufferConfig(max_observations=64)
    buf = TrackBuffer(cfg)
    history: dict[str, tuple[list[float], list[tuple[float, float]]]] = {}
    stream = []  # (stamp, track, x, y)
    for track in range(40):
        start = rng.uniform(-6.0, 1.5)  # some longer than the window, some newer than it
        stamps = start + np.cumsum(rng.choice([0.1, 0.1, 0.1, 0.05, 0.3, 0.7], size=80) + rng.normal(0, 0.01, 80))
        stamps = stamps[stamps < 2.6]
        xy = 1000.0 + np.cumsum(rng.normal(0.0, 1.0, (len(stamps), 2)), axis=0)
        stream += [(s, f"t{track}", float(p[0]), float(p[1])) for s, p in zip(stamps, xy)]
        kept = list(zip(stamps, xy))[-cfg.max_observations:]
        history[f"t{track}"] = ([ns(s) for s, _ in kept], [tuple(p) for _, p in kept])
    for s, track_id, x, y in sorted(stream):  # as a tracker sends them: in time
        assert buf.add(track_id, ns(s), x, y) is None
    t0_ns = ns(2.0)
    w = buf.window(t0_ns)
    assert sorted(w.track_ids) == sorted(history)
    epoch = buf._epoch_ns  # the buffer's own time origin, as window() uses it
    grid = (t0_ns - epoch) * 1e-9 - cfg.step_s * np.arange(cfg.history_steps - 1, -1, -1)
    width = max(len(s) for s, _ in history.values())
    stamps = np.full((len(w.track_ids), width), np.inf)
    xy = np.zeros((len(w.track_ids), width, 2))
    for i, tid in enumerate(w.track_ids):
        s, p = history[tid]
        stamps[i, :len(s)] = [(v - epoch) * 1e-9 for v in s]
        xy[i, :len(p)] = p
    stamps[stamps > grid[-1] + cfg.tolerance_s + ROUNDING_SLACK_S] = np.inf
    want_xy, want_valid = resample_many(stamps, xy, grid, cfg.tolerance_s, cfg.max_interp_gap_s)
    extrapolate_to_t0(stamps, xy, grid[-1], want_xy, want_valid, cfg.seen_within_s, cfg.max_interp_gap_s)
    assert w.valid.any() and not w.valid.all()  # gaps and late starts are there
    np.testing.assert_array_equal(w.valid, want_valid)
    np.testing.assert_array_equal(w.xy, want_xy)  # the same arithmetic on the same observations


def test_a_tracker_that_stamps_each_object_at_its_own_time_is_seen_at_t0() -> None:
    """Stamps spread over a step (each object at its own detection time): every track whose
    newest observation is at most seen_within_s old counts as seen at t0, at the position its
    last two observations extrapolate to; the rest of the window is as without it."""
    on, off = TrackBuffer(BufferConfig(seen_within_s=0.09)), TrackBuffer(BufferConfig(seen_within_s=0.0))
    offsets = np.linspace(0.0, 0.085, 8)  # [8] s after each step's start: the tracker's own stamps
    for k in range(25):
        for a, off_s in enumerate(offsets):
            t = 0.1 * k + off_s
            for buf in (on, off):
                buf.add(f"a{a}", ns(t), 1000.0 + 12.0 * t, 500.0 + 3.0 * a - 0.5 * t)
    t0 = 0.1 * 24 + offsets[-1]  # the newest stamp, as the node takes it
    w_on, w_off = on.window(ns(t0)), off.window(ns(t0))
    assert w_on.valid[:, -1].all()
    assert w_off.valid[:, -1].sum() == int((t0 - (2.4 + offsets) <= 0.05).sum())  # half a step only
    truth = np.stack([1000.0 + 12.0 * t0 + 0 * offsets, 500.0 + 3.0 * np.arange(8) - 0.5 * t0], axis=1)
    np.testing.assert_allclose(w_on.xy[:, -1], truth, atol=1e-6)
    np.testing.assert_array_equal(w_on.valid[:, :-1], w_off.valid[:, :-1])  # only t0 differs
    np.testing.assert_array_equal(w_on.xy[:, :-1], w_off.xy[:, :-1])
    assert len(w_on.eligible_focals(2)) == 8


def test_a_previous_frame_a_single_observation_or_a_gap_is_not_seen_at_t0() -> None:
    """Extrapolation to t0 never invents a track the tracker did not report this step: its
    previous frame (a step old), a track seen once (no velocity), or one whose last two
    observations are farther apart than max_interp_gap_s."""
    buf = TrackBuffer(BufferConfig(seen_within_s=0.09))
    for k in range(10):
        buf.add("steady", ns(0.1 * k), 10.0 * k, 0.0)
        if k < 9:
            buf.add("gone", ns(0.1 * k), 10.0 * k, 5.0)  # not reported at the newest step
    buf.add("once", ns(0.9 - 0.06), 0.0, 9.0)
    buf.add("gap", ns(0.2), 0.0, 12.0)
    buf.add("gap", ns(0.9 - 0.06), 6.0, 12.0)  # 0.64 s after the one before it
    w = buf.window(ns(0.9))
    seen = dict(zip(w.track_ids, w.valid[:, -1]))
    assert seen == {"steady": True, "gone": False, "once": False, "gap": False}
    with pytest.raises(ValueError, match="seen_within_s"):
        BufferConfig(seen_within_s=0.1)


def test_an_observation_exactly_between_two_grid_steps_counts_for_both() -> None:
    """Stamped half a step off the grid (a spread tracker's object in mid-sweep): every grid
    step is observed, whatever the rounding of the seconds since the buffer's epoch."""
    buf = TrackBuffer()
    for k in range(30):
        buf.add("mid", ns(0.1 * k + 0.05), 3.0 * k, 0.0)
    for t0 in (2.45, 2.5, 2.55):  # t0 on, off and again on the half-step
        w = buf.window(ns(t0))
        assert w.valid.all(), (t0, w.valid.astype(int).tolist())


def test_two_detections_a_moment_apart_give_no_velocity_to_extrapolate() -> None:
    """Two near-duplicate detections (0.1 ms apart, 5 cm of noise) would extrapolate to tens
    of metres: such a pair gives no velocity, and the track is not seen at t0 60 ms later."""
    buf = TrackBuffer(BufferConfig(seen_within_s=0.09))
    for k in range(5):
        buf.add("car", ns(0.1 * k), 1.0 * k, 0.0)
    buf.add("car", ns(0.4001), 4.05, 0.0)
    w = buf.window(ns(0.46))
    assert not w.valid[0, -1]
