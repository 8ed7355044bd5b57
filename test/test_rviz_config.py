"""The shipped RViz config (rviz/eqdrive.rviz) shows what the node reads and publishes:
its topics, with QoS a latched map and a reliable output need, in the node's frame."""

from __future__ import annotations

from pathlib import Path

import yaml

from eqdrive_ros.bags.topics import CENTERLINES, PREDICTIONS

REPO = Path(__file__).resolve().parents[1]


def test_rviz_config_matches_the_node() -> None:
    cfg = yaml.safe_load((REPO / "rviz" / "eqdrive.rviz").read_text())
    manager = cfg["Visualization Manager"]
    displays = {d["Topic"]["Value"]: d for d in manager["Displays"] if d["Class"] == "rviz_default_plugins/MarkerArray"}
    assert set(displays) == {CENTERLINES, PREDICTIONS}
    # the centerlines are latched (transient local): a volatile reader would never see them
    assert displays[CENTERLINES]["Topic"]["Durability Policy"] == "Transient Local"
    assert all(d["Topic"]["Reliability Policy"] == "Reliable" for d in displays.values())
    params = yaml.safe_load((REPO / "config" / "predictor.yaml").read_text())
    frame = next(iter(params.values()))["ros__parameters"]["frame_id"]
    assert manager["Global Options"]["Fixed Frame"] == frame
