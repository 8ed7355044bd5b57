"""SceneBatch -> EqDrive -> ranked forecasts in the map frame (shared by eval and node)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eqdrive_ros.core.scene_builder import SceneBatch, SceneConfig
from eqdrive_ros.model.checkpoint import load_checkpoint
from eqdrive_ros.model.config import INFERENCE_KEYS, EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive, EqDriveOutput

MIN_SPLIT_ROWS = 16  # Forecaster.split: a part smaller than this is not worth a thread


def scene_config_for(cfg: EqDriveConfig, **overrides: float) -> SceneConfig:
    """The scene geometry a model was built for: the ONE place that ties the model's sizes
    (agents, lanes, lane points, candidate sampling) to the SceneBuilder, so training,
    evaluation and the node build identical inputs."""
    behind = cfg.lane_origin_index * cfg.lane_spacing_m
    ahead = (cfg.lane_points - 1 - cfg.lane_origin_index) * cfg.lane_spacing_m
    return SceneConfig(t_in=cfg.t_in, t_out=cfg.t_out, num_agents=cfg.num_agents, num_lanes=cfg.num_lanes,
                       lane_points=cfg.lane_points, lane_behind_m=behind, lane_ahead_m=ahead, **overrides)


@dataclass
class ModelInputs:
    agents: torch.Tensor  # [B, A, T_in, 2]
    agent_mask: torch.Tensor  # [B, A, T_in] bool
    lanes: torch.Tensor  # [B, L, K, 2]
    lane_mask: torch.Tensor  # [B, L] bool
    future: torch.Tensor | None = None  # [B, A, T_out, 2]
    future_mask: torch.Tensor | None = None  # [B, A, T_out] bool

    def to(self, device: torch.device | str) -> "ModelInputs":
        """The same inputs on ``device`` (a no-op on the CPU)."""
        def move(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.to(device, non_blocking=True)

        return ModelInputs(move(self.agents), move(self.agent_mask), move(self.lanes), move(self.lane_mask),
                           move(self.future), move(self.future_mask))


def model_inputs(batch: SceneBatch, rows: np.ndarray | slice | None = None, dtype: torch.dtype = torch.float32) -> ModelInputs:
    """Tensors of ``batch`` (optionally only ``rows``); no copy where numpy allows it."""
    rows = slice(None) if rows is None else rows

    def t(a: np.ndarray | None, floating: bool = True) -> torch.Tensor | None:
        if a is None:
            return None
        x = torch.from_numpy(np.ascontiguousarray(a[rows]))
        return x.to(dtype) if floating else x

    return ModelInputs(
        t(batch.agents), t(batch.agent_mask, False), t(batch.lanes), t(batch.lane_mask, False),
        t(batch.future), t(batch.future_mask, False),
    )


def run_model(model: EqDrive, inputs: ModelInputs) -> EqDriveOutput:
    return model(inputs.agents, inputs.agent_mask, inputs.lanes, inputs.lane_mask)


@dataclass
class Forecast:
    """Focal-agent forecasts, modes ranked by probability (rank 0 = most likely)."""

    focal_ids: list[str]  # [B]
    origin: np.ndarray  # [B, 2] float64, map frame
    traj_centred: np.ndarray  # [B, H, T_out, 2] float32, relative to origin
    probs: np.ndarray  # [B, H] float32, rows sum to 1, descending

    @property
    def traj(self) -> np.ndarray:
        """[B, H, T_out, 2] float64 in the map frame."""
        return self.traj_centred.astype(np.float64) + self.origin[:, None, None, :]


def merge_forecasts(batch: SceneBatch, rows: list[np.ndarray], parts: list[Forecast]) -> Forecast:
    """One Forecast for ``batch`` from the forecasts of its row subsets (``rows[i]`` answered
    by ``parts[i]``; together every row once), in the batch's row order."""
    first = parts[0]
    traj = np.empty((len(batch),) + first.traj_centred.shape[1:], dtype=first.traj_centred.dtype)
    probs = np.empty((len(batch),) + first.probs.shape[1:], dtype=first.probs.dtype)
    for r, fc in zip(rows, parts):
        traj[r], probs[r] = fc.traj_centred, fc.probs
    return Forecast(list(batch.focal_ids), batch.origin, traj, probs)


def apply_inference_settings(model: torch.nn.Module, overrides: dict[str, object]) -> EqDriveConfig:
    """Change inference-only config fields of ``model`` and of every submodule holding its
    config (validated; ``ValueError`` for other keys or bad values). Returns the new config."""
    bad = sorted(set(overrides) - set(INFERENCE_KEYS))
    if bad:
        raise ValueError(f"{bad} cannot change after training; inference settings are {list(INFERENCE_KEYS)}")
    if not overrides:
        return model.cfg  # type: ignore[return-value]
    for module in model.modules():  # each its own config (ensemble members may differ)
        if isinstance(getattr(module, "cfg", None), EqDriveConfig):
            module.cfg = module.cfg.replace(**overrides)
    return model.cfg  # type: ignore[return-value]


def rank_modes(traj: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort modes by probability, descending (stable). traj [B, H, T, 2], probs [B, H]."""
    order = np.argsort(-probs, axis=1, kind="stable")
    return np.take_along_axis(traj, order[:, :, None, None], axis=1), np.take_along_axis(probs, order, axis=1)


class Forecaster:
    """A loaded model that turns SceneBatches into ranked Forecasts, in batches.

    ``backend`` (backends.py): ``torch`` or ``onnx`` (ONNX Runtime for the network, torch
    for the goal selection); either predicts the focal slot only. A model that is not an
    EqDrive (an ensemble) runs its full forward in torch."""

    def __init__(self, model: torch.nn.Module, max_batch: int = 256, backend: str = "torch", threads: int = 1,
                 split: int = 1):
        from eqdrive_ros.backends import make_backend

        self.model = model.eval()
        self.max_batch = max_batch
        self.threads = threads
        self.backend = make_backend(backend, model, threads) if isinstance(model, EqDrive) else None
        # split > 1: a batch of at least split * MIN_SPLIT_ROWS rows runs as ``split`` parts on
        # as many threads (ONNX Runtime releases the GIL: the parts run at once)
        self.split = max(int(split), 1)
        self._executor: ThreadPoolExecutor | None = None

    @classmethod
    def from_checkpoint(cls, path: Path, max_batch: int = 256, backend: str = "torch", threads: int = 1,
                        split: int = 1) -> "Forecaster":
        model, _ = load_checkpoint(path)
        return cls(model, max_batch, backend, threads, split)

    @property
    def backend_name(self) -> str:
        return self.backend.name if self.backend is not None else "torch"

    def with_settings(self, **overrides: object) -> "Forecaster":
        """This model with inference-only config fields changed (``INFERENCE_KEYS``: the goal
        selection's objective and pools), in place; returns self. Other keys are refused:
        they would change what the weights mean. The ONNX graph has them baked in: with
        backend onnx a change exports the graph anew (cached per settings)."""
        from eqdrive_ros.backends import make_backend

        apply_inference_settings(self.model, overrides)
        if self.backend is not None and self.backend.name == "onnx" and overrides:
            self.backend = make_backend("onnx", self.model, self.threads)
        return self

    def _focal(self, inputs: ModelInputs) -> tuple[torch.Tensor, torch.Tensor]:
        if self.backend is not None:
            return self.backend(inputs.agents, inputs.agent_mask, inputs.lanes, inputs.lane_mask)
        out = run_model(self.model, inputs)
        return out.traj[:, 0], out.probs

    def predict_one_call(self, batch: SceneBatch) -> Forecast:
        """The batch in one call of the network on this thread (no split): for a caller
        that schedules the parts itself (history_routing.py)."""
        return self._predict(batch)

    @property
    def parallel_rows(self) -> int:
        """The smallest batch that runs on all ``split`` threads (1 without a split): below
        it a batch costs about ``split`` times as much per row."""
        return 1 if self.split == 1 else self.split * MIN_SPLIT_ROWS

    def predict(self, batch: SceneBatch) -> Forecast:
        if self.split == 1 or len(batch) < self.split * MIN_SPLIT_ROWS:
            return self._predict(batch)
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=self.split - 1, thread_name_prefix="forecast-split")
        rows = np.array_split(np.arange(len(batch)), self.split)
        pending = [self._executor.submit(self._predict, batch.select(r)) for r in rows[1:]]
        done = [self._predict(batch.select(rows[0]))] + [p.result() for p in pending]
        return merge_forecasts(batch, rows, done)

    def close(self) -> None:
        """Stop the split's helper threads (predict starts them again when needed)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    @torch.inference_mode()
    def _predict(self, batch: SceneBatch) -> Forecast:
        trajs, probs = [], []
        device = next(self.model.parameters()).device
        for start in range(0, len(batch), self.max_batch):
            traj, prob = self._focal(model_inputs(batch, slice(start, start + self.max_batch)).to(device))
            trajs.append(traj.float().cpu().numpy())  # focal slot: [b, H, T_out, 2]
            probs.append(prob.float().cpu().numpy())
        h = self.model.cfg.num_modes
        t_out = self.model.cfg.t_out
        traj = np.concatenate(trajs) if trajs else np.zeros((0, h, t_out, 2), np.float32)
        prob = np.concatenate(probs) if probs else np.zeros((0, h), np.float32)
        traj, prob = rank_modes(traj, prob)
        return Forecast(list(batch.focal_ids), batch.origin, traj, prob)
