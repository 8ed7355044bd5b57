"""MLP baseline (DESIGN §3 calibration): a 3-layer MLP on the focal agent's own past.

Inputs are the focal history in its own frame (origin at its last position, x along its
recent displacement); outputs are H trajectories in that frame and H logits. Trained
winner-takes-all + cross-entropy on the same samples and split as EqDrive. It ignores
neighbours and the map on purpose: it is the bar that interactions and lanes must beat.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.inference import rank_modes

LOG = logging.getLogger(__name__)
FORMAT = "eqdrive-mlp-baseline"


@dataclass(frozen=True)
class MlpConfig:
    t_in: int = 20
    t_out: int = 30
    num_modes: int = 6
    hidden: int = 256
    heading_window: int = 10  # steps of displacement that define the agent frame
    min_heading_m: float = 0.5  # below this displacement the frame is not rotated
    beta: float = 0.5
    epochs: int = 60
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-2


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


class MlpBaseline(nn.Module):
    def __init__(self, cfg: MlpConfig):
        super().__init__()
        self.cfg = cfg
        out = cfg.num_modes * cfg.t_out * 2 + cfg.num_modes
        self.net = nn.Sequential(
            nn.Linear(cfg.t_in * 3, cfg.hidden), nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(),
            nn.Linear(cfg.hidden, out),
        )

    def forward(self, hist: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """hist [B, T_in, 2] agent frame, valid [B, T_in] -> traj [B, H, T_out, 2], logits [B, H]."""
        x = torch.cat([hist.flatten(1) / 10.0, valid.float()], dim=1)
        y = self.net(x)
        h, t = self.cfg.num_modes, self.cfg.t_out
        traj = y[:, : h * t * 2].view(-1, h, t, 2) * 10.0
        return traj, y[:, h * t * 2 :]


def _inputs(batch: SceneBatch, rows: np.ndarray, cfg: MlpConfig) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    rot = agent_frame(batch.agents[rows], batch.agent_mask[rows], cfg)  # [b, 2, 2]
    hist = np.einsum("bij,btj->bti", rot, batch.agents[rows, 0].astype(np.float64))
    valid = batch.agent_mask[rows, 0]
    hist = np.where(valid[..., None], hist, 0.0)
    return torch.from_numpy(hist.astype(np.float32)), torch.from_numpy(valid), rot


def train_mlp_baseline(batch: SceneBatch, cfg: MlpConfig | None = None, seed: int = 0) -> MlpBaseline:
    """Fit on the focal slot of every sample in ``batch`` (needs futures)."""
    cfg = cfg or MlpConfig()
    assert batch.future is not None and batch.future_mask is not None
    torch.manual_seed(seed)
    model = MlpBaseline(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rows_all = np.flatnonzero(batch.future_mask[:, 0].all(1))
    hist, valid, rot = _inputs(batch, rows_all, cfg)
    fut = torch.from_numpy(np.einsum("bij,btj->bti", rot, batch.future[rows_all, 0].astype(np.float64)).astype(np.float32))
    rng = np.random.default_rng(seed)
    steps = max(1, len(rows_all) // cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs * steps)
    for epoch in range(cfg.epochs):
        order = rng.permutation(len(rows_all))
        for i in range(steps):
            idx = torch.from_numpy(order[i * cfg.batch_size : (i + 1) * cfg.batch_size])
            traj, logits = model(hist[idx], valid[idx])
            ade = ((traj - fut[idx][:, None]) ** 2).sum(-1).clamp_min(1e-12).sqrt().mean(-1)  # [b, H]
            best = ade.detach().argmin(1)
            loss = cfg.beta * ade.gather(1, best[:, None]).mean() + (1 - cfg.beta) * nn.functional.cross_entropy(logits, best)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return model.eval()


@torch.inference_mode()
def predict_mlp(model: MlpBaseline, batch: SceneBatch) -> tuple[np.ndarray, np.ndarray]:
    """([B, H, T_out, 2] centred metres, [B, H] probabilities), modes ranked."""
    rows = np.arange(len(batch))
    hist, valid, rot = _inputs(batch, rows, model.cfg)
    traj, logits = model(hist, valid)
    traj = np.einsum("bji,bhtj->bhti", rot, traj.double().numpy())  # back to the centred map frame
    return rank_modes(traj, torch.softmax(logits, -1).double().numpy())


def save_mlp(path: Path, model: MlpBaseline, extra: dict) -> None:
    torch.save({"format": FORMAT, "config": asdict(model.cfg), "state_dict": model.state_dict(), "extra": extra}, path)


def load_mlp(path: Path) -> MlpBaseline:
    data = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path}: not an eqdrive MLP baseline checkpoint")
    model = MlpBaseline(MlpConfig(**data["config"]))
    model.load_state_dict(data["state_dict"])
    return model.eval()
