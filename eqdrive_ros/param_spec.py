"""One parameter of an executable: name, default, description, range or choices.

Torch-free and ROS-free, so that every executable's table (core/params.py for the
predictor, ros/map_server.py) and the ROS descriptors made from it (ros/executable.py)
share one record.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Param:
    name: str
    default: object
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()  # the allowed values of a string parameter (empty: any)
