"""Polyline geometry shared by the map readers, the lane index and the baselines."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def arc_lengths(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length at every point of a polyline: [n, 2] -> [n] (starts at 0)."""
    seg = np.diff(xy, axis=0)
    return np.concatenate([[0.0], np.cumsum(np.sqrt((seg * seg).sum(-1)))])


def points_at(xy: np.ndarray, s: np.ndarray, arc: np.ndarray | None = None) -> np.ndarray:
    """Points at arc lengths ``s`` [m] along polyline ``xy`` [n, 2] (clamped to its ends)."""
    arc = arc_lengths(xy) if arc is None else arc
    return np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=-1)


def densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """Polyline ``points`` [n, 2] resampled so no step exceeds ``spacing``: [m, 2].

    Every input point is kept; each segment of length ``L`` is split into
    ``ceil(L / spacing)`` equal parts. Repeated consecutive points are dropped.
    """
    return densify_many([points], spacing)[0]


def densify_many(polylines: Sequence[np.ndarray], spacing: float) -> list[np.ndarray]:
    """:func:`densify` for many polylines [n_i, 2] at once (one vectorised pass)."""
    if not polylines:
        return []
    sizes = np.array([len(line) for line in polylines])  # [C]
    if (sizes < 1).any():
        raise ValueError("cannot densify an empty polyline")
    points = np.concatenate(polylines, axis=0).astype(np.float64, copy=False)  # [P, 2]
    last = np.zeros(len(points), dtype=bool)  # [P] last point of its polyline
    last[np.cumsum(sizes) - 1] = True
    steps = np.zeros_like(points)  # [P, 2] vector to the next point of the same polyline
    steps[:-1] = points[1:] - points[:-1]
    steps[last] = 0.0
    lengths = np.hypot(steps[:, 0], steps[:, 1])  # [P]
    emitted = np.where(last, 1, np.ceil(lengths / spacing).astype(np.int64))  # [P] points each emits
    source = np.repeat(np.arange(len(points)), emitted)  # [M]
    offset = np.arange(source.size) - np.repeat(np.cumsum(emitted) - emitted, emitted)  # [M]
    fraction = offset / np.maximum(emitted, 1)[source]  # [M]
    dense = points[source] + fraction[:, None] * steps[source]  # [M, 2]
    per_line = np.add.reduceat(emitted, np.cumsum(sizes) - sizes)  # [C]
    return np.split(dense, np.cumsum(per_line)[:-1])
