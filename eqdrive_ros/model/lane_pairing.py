"""Lane pairing: every lane candidate paired with the focal agent's own state, then
max-pooled -- what an MLP given the same lanes does best (DESIGN §3).

Used by both focal decoders (lane_decoder.py, goal_decoder.py). Frame F throughout
(invariant inputs). Shapes: B scenes, L candidates, K points, P = paired points.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .layers import GroupMLP


def pair_candidates(pair: nn.Module, no_pair: Tensor, index: list[int], g_shared: Tensor, h_focal: Tensor,
                    lanes_f: Tensor, lane_valid: Tensor) -> tuple[Tensor, Tensor]:
    """g_shared [B, 2C] focal G in F, h_focal [B, D], lanes_f [B, L, K, 2] in F, lane_valid
    [B, L] -> per-candidate pairs [B, L, D] (zero where invalid) and their max-pool [B, D]
    (``no_pair`` [D] where a scene has no candidate). ``pair`` maps
    [2C + D + 2P] -> [D] with a final activation (>= 0); ``index`` the P paired points."""
    B, L = lanes_f.shape[:2]
    pts = lanes_f[:, :, index]  # [B, L, P, 2]
    state = torch.cat([g_shared, h_focal], dim=-1)  # [B, 2C + D]
    pair_in = torch.cat([state.unsqueeze(1).expand(B, L, -1), pts.transpose(-1, -2).reshape(B, L, 2 * len(index))], -1)
    cand = pair(pair_in)  # [B, L, D]
    pooled = torch.where(lane_valid.unsqueeze(-1), cand, float("-inf")).amax(1) if L else \
        cand.new_full((B, cand.shape[-1]), float("-inf"))
    pooled = torch.where(lane_valid.any(1, keepdim=True), pooled, no_pair.expand(B, -1))  # [B, D]
    return torch.where(lane_valid.unsqueeze(-1), cand, 0.0), pooled


def pairing_layers(cfg: EqDriveConfig) -> tuple[list[int], GroupMLP, nn.Parameter]:
    """The paired point indices, the pairing MLP [2C + D + 2P] -> [D] and the learned
    "no candidate" vector [D] (both decoders build theirs here)."""
    D, C = cfg.hidden, cfg.channels
    index = list(range(cfg.lane_origin_index, cfg.lane_points, cfg.lane_pair_stride))
    pair = GroupMLP(1, (2 * C + D + 2 * len(index), cfg.lane_decoder_hidden, D),
                    dropout=cfg.dropout, final_act=True, act=cfg.activation)
    return index, pair, nn.Parameter(torch.randn(D) * (D ** -0.5))


class LanePairing(nn.Module):
    """The pairing MLP and its "no candidate" vector as one module."""

    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        self.index, self.pair, self.no_pair = pairing_layers(cfg)

    def forward(self, g_shared: Tensor, h_focal: Tensor, lanes_f: Tensor, lane_valid: Tensor) -> tuple[Tensor, Tensor]:
        return pair_candidates(self.pair, self.no_pair, self.index, g_shared, h_focal, lanes_f, lane_valid)
