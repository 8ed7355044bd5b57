"""The predictor's parameters: names, defaults, ranges, and the params-file format.

One table for the ROS node (which declares them with descriptors and ranges) and the
offline bag replay (which reads the same ``--params-file`` YAML without ROS).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from eqdrive_ros.backends import BACKENDS, DEFAULT_BACKEND
from eqdrive_ros.core.predictor_core import CoreConfig
from eqdrive_ros.errors import UsageError
from eqdrive_ros.param_spec import Param

NODE_NAME = "eqdrive_predictor"
# The node's default budget for a whole cycle at rate_hz 10 (docs/performance.md): on a fast day it hardly caps
# 128 agents (124-127 of 127 by the model) and cuts 256 to ~70-110 (cycle 57 ms p50 against 83 ms with the
# model's share alone at 60, in one run); 50 was level within the runs' spread. The library's CoreConfig keeps
# 0 (off), and offline replays run without it (offline_core_config).
DEFAULT_CYCLE_BUDGET_MS = 60.0


PARAMS = (
    Param("model_path", "", "EqDrive checkpoint; empty = the shipped share/eqdrive_ros/models/eqdrive_av1.pt"),
    Param("short_history_below_steps", 20, "agents observed at fewer past steps than this (tracks picked up during "
          "the last history_steps) are forecast by the short-history model, the others by model_path; 0 = off. "
          "Default: every track without a full history (out of fold on Argoverse 1 tracks with a short past: "
          "minFDE -25 %, MR -34 %; model card); at most history_steps", 0, 200),
    Param("model_split", 2, "the main model's agents run as this many parts on as many threads at once (ONNX "
          "Runtime releases the GIL; parts of at least 16 agents; 1 = one forward). Default 2: at 128 agents "
          "beside a tracker and a planner on 2 cores, model time 64-65 -> 46-51 ms, latency p99 188-232 -> "
          "153-163 ms (bench/bench_e2e.py)", 1, 8),
    Param("short_history_parallel", True, "run the two models' rows at once on max(model_split, 2) threads "
          "(ONNX Runtime releases the GIL), balanced by rows: a cycle waits for the longest thread, not the sum"),
    Param("short_history_model_path", "", "checkpoint for the short-history agents; empty = the shipped "
          "share/eqdrive_ros/models/eqdrive_av1_short.pt, used only when model_path is the shipped model"),
    Param("frame_id", "map", "the fixed frame: inputs in any other frame are dropped, outputs use it"),
    Param("rate_hz", 10.0, "prediction cycles per second", 0.1, 50.0),
    Param("history_steps", 20, "observed 0.1 s steps fed to the model (must match the model's t_in)", 2, 200),
    Param("track_timeout_s", 2.0, "forget a track not seen for this long", 0.1, 60.0),
    Param("seen_within_ms", 90.0, "a track counts as seen at t0 when its newest observation is at most this old "
          "(beyond half a step its t0 position is extrapolated at the velocity of its last two observations): "
          "trackers that stamp each object at its own detection time spread one step's stamps; below one step, "
          "so that a tracker's previous frame does not count; 50 or less = within half a step only", 0.0, 99.0),
    Param("max_tracks", 512, "tracks buffered at most (a flood of ids evicts the least recently seen)", 2, 100_000),
    Param("max_agents", 128, "agents predicted by the model per cycle at most: the nearest to the ego "
          "(~/input/ego) first, without an ego the most recently seen (half of the slots rotate through the "
          "others with reuse_max_age_s > 0); the other agents seen at t0 get their recent model forecast "
          "('prev') or a constant-velocity one ('cv')", 1, 4096),
    Param("cycle_budget_ms", DEFAULT_CYCLE_BUDGET_MS, "> 0: the whole cycle's time, input to output "
          "published: the model predicts at most (budget - moving average of the cycle's fixed part: track "
          "window, re-based and cv forecasts, serialising, publishing) / (moving average of its agents' scene "
          "build + forward ms per agent) agents a cycle (at least 16, or the rows that run on all model_split "
          "threads: 32 at 2; at most max_agents), the nearest to the ego first, the rest as over max_agents: a "
          "cycle that would overrun the period is cut to fit (about 0.6 of the period; the default is for "
          "rate_hz 10); 0 = off, every agent up to max_agents by the model however long it takes; scoring "
          "replays (--offline, --lockstep) run without it", 0.0, 1000.0),
    Param("reuse_max_age_s", 2.0, "0 = off (over the cap the nearest get the model, the rest constant velocity); "
          "> 0: half of the model's slots go to the nearest, the other half rotate through the rest (oldest "
          "forecast first), and an agent left out of a cycle gets its model forecast of at most this age, "
          "re-based to t0 and marked 'prev' (else 'cv')", 0.0, 10.0),
    Param("lane_search_radius_m", 20.0, "lanes farther than this from an agent are never its candidates", 1.0, 1000.0),
    Param("input_settle_ms", 20.0, "wait for a step's burst: a step is predicted once every track of the previous "
          "step reported at it (all but 5 %: the rest vanished), or its first observation is this old and its "
          "observations stopped coming (input_quiet_ms); until then its burst may still be arriving and a timer "
          "cycle predicts the previous step; 0 = always the newest", 0.0, 1000.0),
    Param("input_quiet_ms", 10.0, "a step's burst goes on while its observations come less than this apart: an "
          "incomplete step waits input_settle_ms and then until its messages stop, at most one step (0.1 s) after "
          "the burst began (a Python tracker on a loaded machine can take longer than input_settle_ms to publish "
          "128 messages); 0 = an incomplete step is predicted input_settle_ms after its first message, however "
          "many are still coming", 0.0, 100.0),
    Param("cycle_on_input", True, "run the cycle as soon as a step's burst is complete (every track of the previous "
          "step reported) instead of at the next timer tick; the timer still runs at rate_hz when input stops"),
    Param("backend", DEFAULT_BACKEND, "how the network runs: onnx (ONNX Runtime, the whole focal inference as one graph; "
          "measured faster in the node; the first start with a new model exports it, ~30 s, cached under "
          "~/.cache/eqdrive_ros/onnx) or torch (eager); both choose the same goals", choices=BACKENDS),
    Param("torch_threads", 1, "torch CPU threads (0 = torch default); 1 leaves the other core to the tracker and the "
          "planner beside the node (measured by bench/bench_e2e.py)", 0, 256),
    Param("gc_freeze", True, "after start-up move every object then alive (torch, rclpy, the model: ~200,000) out "
          "of the garbage collector's full collections (gc.freeze): they stop every thread for as long as they "
          "traverse the objects, 60-140 ms with them, a few ms without (docs/performance.md); /diagnostics shows "
          "the collector's pauses either way"),
    Param("managed", False, "true = a ROS 2 managed (lifecycle) node: starts unconfigured; configure loads and warms "
          "the model and subscribes, activate publishes, deactivate pauses the outputs (inputs keep buffering), "
          "cleanup frees the model, shutdown exits; false = all of it at start-up (the node's role only: the offline "
          "replay ignores it)"),
)


def defaults() -> dict[str, Any]:
    return {p.name: p.default for p in PARAMS}


def validate(values: dict[str, Any]) -> dict[str, Any]:
    """Type and range check (the node gets the same checks from rclpy's descriptors)."""
    out = defaults()
    for p in PARAMS:
        if p.name not in values:
            continue
        v = values[p.name]
        kind = type(p.default)
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
            raise UsageError(f"parameter {p.name}: expected {kind.__name__}, got {v!r}")
        if p.low is not None and not (p.low <= v <= p.high):
            raise UsageError(f"parameter {p.name}: {v} is outside [{p.low:g}, {p.high:g}]")
        if p.choices and v not in p.choices:
            raise UsageError(f"parameter {p.name}: {v!r} is not one of {', '.join(p.choices)}")
        out[p.name] = v
    return out


def load_params_file(path: Path, node_name: str = NODE_NAME) -> dict[str, Any]:
    """The ``ros__parameters`` of ``node_name`` in a ROS 2 params file (keys like
    ``/**/eqdrive_predictor``, ``eqdrive_predictor`` or ``/**``), validated."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise UsageError(f"cannot read the params file {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"{path}: expected a mapping of node names to ros__parameters")
    values: dict[str, Any] = {}
    for key, block in data.items():
        name = str(key).rstrip("/").split("/")[-1]
        if name in (node_name, "**"):
            params = block.get("ros__parameters") if isinstance(block, dict) else None
            if not isinstance(params, dict):
                raise UsageError(f"{path}: '{key}' needs a 'ros__parameters' mapping")
            values.update(params)
    unknown = sorted(set(values) - {p.name for p in PARAMS} - {"use_sim_time"})
    if unknown:
        raise UsageError(f"{path}: unknown parameter(s) {', '.join(unknown)}")
    values.pop("use_sim_time", None)
    return validate(values)


def core_config(values: dict[str, Any]) -> CoreConfig:
    """The PredictorCore settings among the parameters."""
    return CoreConfig(frame_id=values["frame_id"], step_s=0.1, track_timeout_s=values["track_timeout_s"],
                      seen_within_s=values["seen_within_ms"] / 1e3, arriving_quiet_s=values["input_quiet_ms"] / 1e3,
                      max_tracks=values["max_tracks"], max_agents=values["max_agents"],
                      lane_search_radius_m=values["lane_search_radius_m"],
                      cycle_budget_ms=values["cycle_budget_ms"], reuse_max_age_s=values["reuse_max_age_s"])


def offline_core_config(values: dict[str, Any]) -> CoreConfig:
    """:func:`core_config` for a replay off the clock (``eqdrive-bag replay --offline``, benchmarks
    that score one): without ``cycle_budget_ms``. There is no deadline to keep, and a budget would
    only make which agents the model takes depend on this machine's speed."""
    return core_config({**values, "cycle_budget_ms": 0.0})


def check_model(values: dict[str, Any], t_in: int, model_path: Path) -> None:
    """The node's start-up check: the history length must be the model's."""
    if values["history_steps"] != t_in:
        raise UsageError(f"history_steps={values['history_steps']} but the model {model_path} was trained with "
                         f"{t_in} steps; set history_steps: {t_in}")
