"""The shipped parameter file declares exactly the node's parameters, with valid values."""

from __future__ import annotations

from pathlib import Path

import yaml

from eqdrive_ros.ros.node import PARAMS

REPO = Path(__file__).resolve().parents[1]


def test_shipped_params_match_the_node() -> None:
    data = yaml.safe_load((REPO / "config" / "predictor.yaml").read_text())
    (key,) = data
    assert key.endswith("eqdrive_predictor")
    params = data[key]["ros__parameters"]
    declared = {p.name: p for p in PARAMS}
    assert set(params) - {"use_sim_time"} == set(declared)
    for name, value in params.items():
        if name == "use_sim_time":
            continue
        p = declared[name]
        assert type(value) is type(p.default), name
        assert value == p.default, f"{name}: file says {value}, node default {p.default}"
        if p.low is not None:
            assert p.low <= value <= p.high, name
