"""Plain records shared by every data reader, the scene builder and the tools.

Coordinates are float64 in the dataset's city frame (values up to ~5 km): they are only
cast to float32 after the scene builder has centred them on a focal agent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Centerline:
    """One lane centerline polyline, points ordered in the direction of travel."""

    lane_id: str
    xy: np.ndarray  # [n, 2] float64, city frame, n >= 2
    # Lane ids this lane continues into, when the map says so (AV1 vector-map XML, AV2
    # maps). None: no topology given -- the lane graph derives successors from
    # coincident endpoints (a lane whose first point lies within a few cm of this
    # lane's last point), as for GeoJSON centerlines, the navmap and ROS strips.
    successors: tuple[str, ...] | None = None


@dataclass
class Scene:
    """One forecasting scene in dense form: every track on a common timestep grid.

    ``xy[i, t]`` is track ``i`` at timestep ``t``; ``valid[i, t]`` says whether it was
    observed there (invalid entries are NaN in ``xy`` and must never be read).
    Steps ``0 .. num_observed-1`` are the observation; later steps are the future
    (ground truth), absent for test-split scenes (``xy.shape[1] == num_observed``).
    """

    scene_id: str
    city: str
    timestamps: np.ndarray  # [T] float64 seconds, raw (not necessarily evenly spaced)
    track_ids: list[str]  # [N]
    object_types: list[str]  # [N] e.g. "AGENT", "AV", "OTHERS" (AV1) or AV2 types
    xy: np.ndarray  # [N, T, 2] float64
    valid: np.ndarray  # [N, T] bool
    num_observed: int  # 20 for AV1, 50 for AV2
    focal_index: int  # index of the focal agent ("AGENT" in AV1, focal_track_id in AV2)
    lanes: list[Centerline] | None = None  # AV2 scenes carry their own lane map
    source: Path | None = None
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[1])

    @property
    def has_future(self) -> bool:
        return self.num_steps > self.num_observed
