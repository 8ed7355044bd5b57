"""How a Forecaster runs the network: torch eager, or ONNX Runtime.

Both answer the focal slot only (``EqDrive.forward_focal``: a goal-decoder model skips
the per-mode heads, which predict the neighbour slots nobody publishes). ``onnx`` runs
the whole focal inference -- proposals, goal selection, completion -- as one exported
graph (model/export.py) in ONNX Runtime; it chooses the same goals as ``torch`` and its
trajectories agree within 1e-3 m (test_backends.py). One call per batch leaves the
Python interpreter to the node's input callbacks while it runs. The exported graph is
cached under ``$XDG_CACHE_HOME/eqdrive_ros/onnx`` (``~/.cache`` by default), keyed by the
weights, the config and the torch version: the first start with a new model (or new
inference settings) exports it (~30 s on this 2-core machine), later ones load it in well
under a second.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from eqdrive_ros.errors import UsageError
from eqdrive_ros.model.eqdrive import EqDrive
from eqdrive_ros.model.export import ExportError

LOG = logging.getLogger(__name__)

BACKENDS = ("torch", "onnx")
# The node's default: measured faster in the node (bench/bench_e2e.py, 128 agents, tracker
# and planner beside it: 10.00 Hz, p99 153-157 ms with onnx; 9.25-9.62 Hz, p99 264-287 ms with
# torch, whose many small operators compete with the input callbacks for the GIL)
DEFAULT_BACKEND = "onnx"
CACHE_ENV = "XDG_CACHE_HOME"
FALLBACK_LOG_EVERY = 100  # after the first, every this many ONNX Runtime failures are logged


class Backend(Protocol):
    name: str

    def __call__(self, agents: torch.Tensor, agent_mask: torch.Tensor, lanes: torch.Tensor,
                 lane_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Model inputs -> focal trajectories [B, H, T_out, 2] (metres, input frame) and
        probabilities [B, H]."""
        ...


class TorchBackend:
    name = "torch"

    def __init__(self, model: EqDrive) -> None:
        self.model = model

    def __call__(self, agents: torch.Tensor, agent_mask: torch.Tensor, lanes: torch.Tensor,
                 lane_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if agents.shape[0] == 0:
            return _no_forecast(self.model, agents)
        return self.model.forward_focal(agents, agent_mask, lanes, lane_mask)


def onnx_cache_dir() -> Path:
    base = os.environ.get(CACHE_ENV) or str(Path.home() / ".cache")
    return Path(base) / "eqdrive_ros" / "onnx"


class OnnxBackend:
    """The focal inference (model/export.py) in ONNX Runtime on the CPU."""

    name = "onnx"

    def __init__(self, model: EqDrive, threads: int = 1, cache_dir: Path | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:
            raise UsageError(f"backend onnx needs onnxruntime ({exc}); install requirements.txt "
                             "or use backend torch") from None
        from eqdrive_ros.model.export import export_onnx, graph_key  # torch.onnx: imported on first use

        if model.goal_decoder is None:
            raise UsageError("backend onnx needs a goal-decoder model; use backend torch for this one")
        self.model = model.eval()
        path = Path(cache_dir or onnx_cache_dir()) / f"focal-{graph_key(model)}.onnx"
        if not path.is_file():
            LOG.info("exporting the model to ONNX (once per model and release): %s", path)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _quiet_exporter_logs()
                export_onnx(model, path)
        self.path = path
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(int(threads), 1)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # idle threads sleep: the
        opts.log_severity_level = 3  # other core belongs to the tracker and the planner
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.fallbacks = 0  # batches ONNX Runtime failed on, answered by torch instead

    def __call__(self, agents: torch.Tensor, agent_mask: torch.Tensor, lanes: torch.Tensor,
                 lane_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if agents.shape[0] == 0:
            return _no_forecast(self.model, agents)
        if not bool(lane_mask.any()):  # no lane candidate at all: the graph's lane rows are empty
            return self.model.forward_focal(agents, agent_mask, lanes, lane_mask)
        feed = {"agents": _np(agents, np.float32), "agent_mask": _np(agent_mask, np.bool_),
                "lanes": _np(lanes, np.float32), "lane_mask": _np(lane_mask, np.bool_)}
        try:
            traj, probs = self.session.run(None, feed)
        except Exception as exc:  # onnxruntime raises its own Fail types; a cycle must not die of one
            self.fallbacks += 1
            if self.fallbacks == 1 or self.fallbacks % FALLBACK_LOG_EVERY == 0:
                LOG.warning("ONNX Runtime failed on a batch of %d scenes (%s); torch answered it (%d so far)",
                            agents.shape[0], str(exc).splitlines()[0][:200], self.fallbacks)
            return self.model.forward_focal(agents, agent_mask, lanes, lane_mask)
        return torch.from_numpy(traj), torch.from_numpy(probs)


def make_backend(name: str, model: EqDrive, threads: int = 1, cache_dir: Path | None = None) -> Backend:
    """``name`` in BACKENDS; ``onnx`` falls back to ``torch`` (with a warning) for a model
    without the goal decoder."""
    if name not in BACKENDS:
        raise UsageError(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")
    if name == "onnx":
        if model.goal_decoder is None:
            LOG.warning("backend onnx: this model has no goal decoder; running it in torch")
            return TorchBackend(model)
        try:
            return OnnxBackend(model, threads, cache_dir)
        except ExportError as exc:  # a model this exporter cannot take: still a working node
            LOG.warning("backend onnx: %s; running the model in torch", exc)
            return TorchBackend(model)
    return TorchBackend(model)


def _no_forecast(model: EqDrive, agents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The answer to an empty batch: [0, H, T_out, 2] and [0, H]."""
    cfg = model.cfg
    return agents.new_zeros(0, cfg.num_modes, cfg.t_out, 2), agents.new_zeros(0, cfg.num_modes)


def _np(x: torch.Tensor, dtype: type) -> np.ndarray:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=dtype)


def _quiet_exporter_logs() -> None:
    for name in ("torch.onnx", "torch.export", "torch._export", "onnxscript", "onnx_ir"):
        logging.getLogger(name).setLevel(logging.ERROR)
