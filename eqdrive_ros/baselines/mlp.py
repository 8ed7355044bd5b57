"""MLP baselines (DESIGN §3 calibration): the bars that interactions and lanes must beat.

Two variants share one input pipeline, one training loop and one checkpoint format:

* ``past`` (:class:`MlpBaseline`): a 3-layer MLP on the focal agent's own past only.
* ``lanes`` (:class:`MlpLanes`, "MLP with lanes"): the same past, embedded by an MLP,
  plus the lane candidates the model sees. Each valid candidate (the first
  ``num_candidates`` of ``SceneBatch.lanes``) contributes ``lane_samples`` points from the
  agent's projection onward (every ``lane_stride``-th point from ``lane_origin_index``,
  ~80 m), in the agent frame; a small MLP on [points; past embedding] per candidate is
  max-pooled over the valid candidates (a learned "no lane" vector when there are none).

Inputs are the focal history in its own frame (origin at its last position, x along its
recent displacement); outputs are H trajectories in that frame and H logits. Trained
winner-takes-all + cross-entropy on the same samples and split as EqDrive. Neither
variant sees neighbours; the past-only one ignores the map on purpose.

Checkpoints are ``{"format", "config", "state_dict", "extra"}``; the format string names
the variant (``eqdrive-mlp-baseline`` = past, ``eqdrive-mlp-lanes`` = lanes), so past-only
checkpoints written before the lanes variant existed still load.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import ClassVar, Union

import numpy as np
import torch
from torch import nn

from eqdrive_ros.core.scene_builder import SceneBatch, SceneConfig
from eqdrive_ros.inference import rank_modes

LOG = logging.getLogger(__name__)
FORMAT = "eqdrive-mlp-baseline"  # the past-only variant (unchanged since the first release)
FORMAT_LANES = "eqdrive-mlp-lanes"
VARIANTS = ("past", "lanes")
_DEFAULT_SCENE = SceneConfig()
DEFAULT_LANE_SAMPLES = 20  # points per candidate seen by the lanes variant


@dataclass(frozen=True)
class MlpConfig:
    t_in: int = 20
    t_out: int = 30
    num_modes: int = 6
    hidden: int = 256  # MLP width (lanes variant: the past embedding and the output head)
    heading_window: int = 10  # steps of displacement that define the agent frame
    min_heading_m: float = 0.5  # below this displacement the frame is not rotated
    scale_m: float = 10.0  # positions are divided by this on input, outputs multiplied
    beta: float = 0.5
    epochs: int = 60
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-2


def candidate_stride(scene: SceneConfig, lane_samples: int) -> int:
    """Point stride that spreads ``lane_samples`` points over a candidate from the projection
    (``scene.lane_origin_index``) to its last point: 4 for the paper geometry (20 points, ~80 m)."""
    ahead = scene.lane_points - 1 - scene.lane_origin_index
    return max(1, ahead // max(lane_samples - 1, 1))


@dataclass(frozen=True)
class MlpLanesConfig(MlpConfig):
    """:class:`MlpConfig` plus the lane candidates. Build it with :meth:`for_scene` to match
    a :class:`SceneConfig` other than the default."""

    num_candidates: int = 6  # the first (best) candidates used
    lane_samples: int = DEFAULT_LANE_SAMPLES
    lane_points: int = _DEFAULT_SCENE.lane_points  # K of the scenes (checked on input)
    lane_origin_index: int = _DEFAULT_SCENE.lane_origin_index  # the agent's projection
    lane_stride: int = candidate_stride(_DEFAULT_SCENE, DEFAULT_LANE_SAMPLES)
    lane_hidden: int = 128

    def __post_init__(self) -> None:
        if self.num_candidates < 1 or self.lane_samples < 1 or self.lane_stride < 1:
            raise ValueError("num_candidates, lane_samples and lane_stride must be positive")
        last = self.lane_origin_index + self.lane_stride * (self.lane_samples - 1)
        if self.lane_origin_index < 0 or last >= self.lane_points:
            raise ValueError(f"lane points {self.lane_origin_index}..{last} (stride {self.lane_stride}) "
                             f"do not fit in candidates of {self.lane_points} points")

    @classmethod
    def for_scene(cls, scene: SceneConfig, **overrides: object) -> "MlpLanesConfig":
        """Candidate sampling matching ``scene``'s lane geometry; ``overrides`` set other fields."""
        samples = int(overrides.get("lane_samples", DEFAULT_LANE_SAMPLES))  # type: ignore[call-overload]
        geometry = {"lane_points": scene.lane_points, "lane_origin_index": scene.lane_origin_index,
                    "lane_stride": candidate_stride(scene, samples)}
        return cls(**{**geometry, **overrides})  # type: ignore[arg-type]

    def point_index(self) -> np.ndarray:
        """[lane_samples] candidate point indices seen by the model."""
        return self.lane_origin_index + self.lane_stride * np.arange(self.lane_samples)


def mlp_config(variant: str, scene: SceneConfig | None = None, **overrides: object) -> MlpConfig:
    """The default config of ``variant`` ("past" or "lanes") for scenes of ``scene``."""
    scene = scene or _DEFAULT_SCENE
    if variant == "past":
        return MlpConfig(t_in=scene.t_in, t_out=scene.t_out, **overrides)  # type: ignore[arg-type]
    if variant == "lanes":
        return MlpLanesConfig.for_scene(scene, t_in=scene.t_in, t_out=scene.t_out, **overrides)
    raise ValueError(f"unknown MLP variant {variant!r}; choose one of {', '.join(VARIANTS)}")


def agent_frame(agents: np.ndarray, mask: np.ndarray, cfg: MlpConfig) -> np.ndarray:
    """Rotation [B, 2, 2] (rows: agent x, y axes) from the focal agent's recent displacement."""
    xy, valid = agents[:, 0].astype(np.float64), mask[:, 0]
    steps = np.arange(valid.shape[1])
    last = np.where(valid, steps, -1).max(1)
    early = np.where(valid & (steps >= (last - cfg.heading_window)[:, None]), steps, 10**9).min(1)
    rows = np.arange(len(last))
    d = xy[rows, last] - xy[rows, np.minimum(early, last)]
    n = np.sqrt((d * d).sum(-1))
    c = np.where(n > cfg.min_heading_m, d[:, 0] / np.maximum(n, 1e-9), 1.0)
    s = np.where(n > cfg.min_heading_m, d[:, 1] / np.maximum(n, 1e-9), 0.0)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)  # [B, 2, 2]


@dataclass
class MlpInputs:
    """Model inputs in the agent frame (metres); ``lanes`` only for the lanes variant."""

    hist: torch.Tensor  # [B, T_in, 2] float32
    valid: torch.Tensor  # [B, T_in] bool
    lanes: torch.Tensor | None = None  # [B, C, P, 2] float32, 0 where masked
    lane_mask: torch.Tensor | None = None  # [B, C] bool

    def __len__(self) -> int:
        return self.hist.shape[0]

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The model's forward arguments."""
        return tuple(t for t in (self.hist, self.valid, self.lanes, self.lane_mask) if t is not None)

    def select(self, idx: torch.Tensor) -> "MlpInputs":
        return MlpInputs(*(None if t is None else t[idx] for t in (self.hist, self.valid, self.lanes, self.lane_mask)))


class _MlpForecaster(nn.Module):
    """Shared output head layout: ``num_modes * t_out * 2`` trajectory values, then logits."""

    variant: ClassVar[str]
    format: ClassVar[str]
    cfg: MlpConfig

    def _out_size(self) -> int:
        return self.cfg.num_modes * self.cfg.t_out * 2 + self.cfg.num_modes

    def _split(self, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """y [B, out] -> traj [B, H, T_out, 2] agent frame (metres), logits [B, H]."""
        h, t = self.cfg.num_modes, self.cfg.t_out
        return y[:, : h * t * 2].view(-1, h, t, 2) * self.cfg.scale_m, y[:, h * t * 2 :]

    def _past_features(self, hist: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """[B, T_in * 3]: scaled positions and the validity flags."""
        return torch.cat([hist.flatten(1) / self.cfg.scale_m, valid.float()], dim=1)


class MlpBaseline(_MlpForecaster):
    """The past-only variant: a 3-layer MLP on the focal history."""

    variant = "past"
    format = FORMAT

    def __init__(self, cfg: MlpConfig):
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(
            nn.Linear(cfg.t_in * 3, cfg.hidden), nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(),
            nn.Linear(cfg.hidden, self._out_size()),
        )

    def forward(self, hist: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """hist [B, T_in, 2] agent frame, valid [B, T_in] -> traj [B, H, T_out, 2], logits [B, H]."""
        return self._split(self.net(self._past_features(hist, valid)))


class MlpLanes(_MlpForecaster):
    """The "MLP with lanes" variant: past embedding + max-pooled lane-candidate features."""

    variant = "lanes"
    format = FORMAT_LANES

    def __init__(self, cfg: MlpLanesConfig):
        super().__init__()
        self.cfg = cfg
        d, e = cfg.hidden, cfg.lane_hidden
        self.past = nn.Sequential(nn.Linear(cfg.t_in * 3, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU())
        self.lane = nn.Sequential(nn.Linear(cfg.lane_samples * 2 + d, e), nn.ReLU(), nn.Linear(e, e), nn.ReLU())
        self.no_lane = nn.Parameter(torch.zeros(e))  # pooled feature of a scene without candidates
        self.head = nn.Sequential(nn.Linear(d + e, d), nn.ReLU(), nn.Linear(d, self._out_size()))

    def forward(self, hist: torch.Tensor, valid: torch.Tensor, lanes: torch.Tensor,
                lane_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """hist [B, T_in, 2], valid [B, T_in], lanes [B, C, P, 2] agent frame, lane_mask [B, C]
        -> traj [B, H, T_out, 2] agent frame, logits [B, H]."""
        past = self.past(self._past_features(hist, valid))  # [B, D]
        c = lanes.shape[1]
        pts = torch.where(lane_mask[:, :, None, None], lanes, 0.0).flatten(2) / self.cfg.scale_m  # [B, C, 2P]
        feat = self.lane(torch.cat([pts, past[:, None].expand(-1, c, -1)], dim=-1))  # [B, C, E]
        feat = feat.masked_fill(~lane_mask[..., None], float("-inf"))
        any_lane = lane_mask.any(1, keepdim=True)  # [B, 1]
        pooled = feat.max(1).values if c else feat.new_full((len(past), self.no_lane.numel()), float("-inf"))
        pooled = torch.where(any_lane, pooled, self.no_lane.expand_as(pooled))  # [B, E], never -inf
        return self._split(self.head(torch.cat([past, pooled], dim=-1)))


MlpModel = Union[MlpBaseline, MlpLanes]
_BY_FORMAT: dict[str, tuple[type[MlpConfig], type[MlpBaseline] | type[MlpLanes]]] = {
    FORMAT: (MlpConfig, MlpBaseline),
    FORMAT_LANES: (MlpLanesConfig, MlpLanes),
}


def build_mlp(cfg: MlpConfig) -> MlpModel:
    """A fresh model of the variant ``cfg`` describes (an MlpLanesConfig -> lanes)."""
    return MlpLanes(cfg) if isinstance(cfg, MlpLanesConfig) else MlpBaseline(cfg)


def mlp_inputs(batch: SceneBatch, rows: np.ndarray, cfg: MlpConfig) -> tuple[MlpInputs, np.ndarray]:
    """Inputs of samples ``rows`` in their agent frames, and the rotations [b, 2, 2]."""
    rot = agent_frame(batch.agents[rows], batch.agent_mask[rows], cfg)  # [b, 2, 2]
    hist = np.einsum("bij,btj->bti", rot, batch.agents[rows, 0].astype(np.float64))
    valid = batch.agent_mask[rows, 0]
    hist = np.where(valid[..., None], hist, 0.0)
    x = MlpInputs(torch.from_numpy(hist.astype(np.float32)), torch.from_numpy(valid))
    if isinstance(cfg, MlpLanesConfig):
        if batch.lanes.shape[2] != cfg.lane_points:
            raise ValueError(f"lane candidates have {batch.lanes.shape[2]} points; the MLP expects {cfg.lane_points}")
        lanes = batch.lanes[rows, : cfg.num_candidates][:, :, cfg.point_index()].astype(np.float64)  # [b, C, P, 2]
        mask = batch.lane_mask[rows, : cfg.num_candidates]  # [b, C]
        lanes = np.where(mask[..., None, None], np.einsum("bij,bcpj->bcpi", rot, lanes), 0.0)
        x.lanes, x.lane_mask = torch.from_numpy(lanes.astype(np.float32)), torch.from_numpy(mask)
    return x, rot


def _wta_loss(traj: torch.Tensor, logits: torch.Tensor, fut: torch.Tensor, beta: float) -> torch.Tensor:
    """traj [b, H, T, 2], logits [b, H], fut [b, T, 2] -> beta * ADE(best) + (1 - beta) * CE(best)."""
    ade = ((traj - fut[:, None]) ** 2).sum(-1).clamp_min(1e-12).sqrt().mean(-1)  # [b, H]
    best = ade.detach().argmin(1)
    return beta * ade.gather(1, best[:, None]).mean() + (1 - beta) * nn.functional.cross_entropy(logits, best)


def _training_data(batch: SceneBatch, cfg: MlpConfig) -> tuple[MlpInputs, torch.Tensor]:
    """Inputs and agent-frame futures [S, T_out, 2] of the samples with a full focal future."""
    if batch.future is None or batch.future_mask is None:
        raise ValueError("MLP training needs ground-truth futures")
    rows = np.flatnonzero(batch.future_mask[:, 0].all(1))
    x, rot = mlp_inputs(batch, rows, cfg)
    fut = np.einsum("bij,btj->bti", rot, batch.future[rows, 0].astype(np.float64))
    return x, torch.from_numpy(fut.astype(np.float32))


def train_mlp_baseline(batch: SceneBatch, cfg: MlpConfig | None = None, seed: int = 0) -> MlpModel:
    """Fit on the focal slot of every sample in ``batch`` (needs futures). The variant
    follows ``cfg``: :class:`MlpConfig` -> past only, :class:`MlpLanesConfig` -> lanes."""
    cfg = cfg or MlpConfig()
    torch.manual_seed(seed)
    model = build_mlp(cfg)
    x, fut = _training_data(batch, cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(seed)
    steps = max(1, len(x) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs * steps)
    model.train()
    for _ in range(cfg.epochs):
        order = rng.permutation(len(x))
        for i in range(steps):
            idx = torch.from_numpy(order[i * cfg.batch_size : (i + 1) * cfg.batch_size])
            traj, logits = model(*x.select(idx).tensors())
            loss = _wta_loss(traj, logits, fut[idx], cfg.beta)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return model.eval()


@torch.inference_mode()
def mlp_loss(model: MlpModel, batch: SceneBatch) -> float:
    """The training loss (WTA ADE + CE, agent frame) on the samples of ``batch`` with futures."""
    x, fut = _training_data(batch, model.cfg)
    traj, logits = model(*x.tensors())
    return float(_wta_loss(traj, logits, fut, model.cfg.beta))


@torch.inference_mode()
def predict_mlp(model: MlpModel, batch: SceneBatch) -> tuple[np.ndarray, np.ndarray]:
    """([B, H, T_out, 2] centred metres, [B, H] probabilities), modes ranked."""
    x, rot = mlp_inputs(batch, np.arange(len(batch)), model.cfg)
    traj, logits = model(*x.tensors())
    traj = np.einsum("bji,bhtj->bhti", rot, traj.double().numpy())  # back to the centred map frame
    return rank_modes(traj, torch.softmax(logits, -1).double().numpy())


def save_mlp(path: Path, model: MlpModel, extra: dict) -> None:
    torch.save({"format": model.format, "config": asdict(model.cfg), "state_dict": model.state_dict(),
                "extra": extra}, path)


def load_mlp(path: Path, variant: str | None = None) -> MlpModel:
    """Either variant (or only ``variant``, "past" / "lanes", when given); ValueError otherwise."""
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") not in _BY_FORMAT:
        raise ValueError(f"{path}: not an eqdrive MLP baseline checkpoint")
    cfg_cls, model_cls = _BY_FORMAT[data["format"]]
    if variant is not None and model_cls.variant != variant:
        raise ValueError(f"{path}: an MLP '{model_cls.variant}' checkpoint, expected '{variant}'")
    known = {f.name for f in fields(cfg_cls)}
    unknown = sorted(set(data["config"]) - known)
    if unknown:
        raise ValueError(f"{path}: unknown MLP config field(s) {unknown} (written by a newer version?)")
    model = model_cls(cfg_cls(**data["config"]))  # type: ignore[arg-type]
    model.load_state_dict(data["state_dict"])
    return model.eval()

