"""Agent-conditioned attention over lane tokens: one map context per agent.

Every agent slot asks its own question of the lanes: the query is its pattern h0 plus a
linear embedding of where it is and how it moves in the focal frame F (last position
and last-step velocity, model units: invariant, since F rotates with the scene). One
multi-head cross-attention over the lane tokens (key-padding mask; the learned "no lane"
token is always a valid key, so no row is all-masked) gives m_i, and the pattern update
h_i <- h_i + MLP([h_i; m_i]) lets the lanes shape each agent's features, not one scene
mean shared by all.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .layers import GroupMLP, maybe_dropout

KINEMATIC_FEATURES = 4  # last position (2) and last velocity (2) in frame F


class AgentLaneAttention(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        d = cfg.hidden
        self.heads = cfg.map_heads
        self.scale = (d // cfg.map_heads) ** -0.5
        self.norm_q = nn.LayerNorm(d)
        self.kin = nn.Linear(KINEMATIC_FEATURES, d)
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.update = GroupMLP(1, (2 * d, cfg.pattern_hidden, d), dropout=cfg.dropout, act=cfg.activation)
        self.p = cfg.dropout

    def forward(self, h: Tensor, kinematics: Tensor, tokens: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """h: [B, A, D] agent patterns; kinematics: [B, A, 4] (position, velocity in F);
        tokens: [B, N, D] lane tokens, valid: [B, N] (token 0 always valid).
        Returns (updated h [B, A, D], lane context m [B, A, D])."""
        B, A, D = h.shape
        N = tokens.shape[1]
        nh = self.heads
        q = self.q(self.norm_q(h) + self.kin(kinematics)).view(B, A, nh, D // nh).transpose(1, 2)  # [B, nh, A, D/nh]
        k, v = self.kv(tokens).view(B, N, 2, nh, D // nh).permute(2, 0, 3, 1, 4)  # [B, nh, N, D/nh] each
        bias = torch.where(valid, 0.0, float("-inf")).to(h.dtype)[:, None, None, :]  # [B, 1, 1, N]
        att = torch.softmax(torch.matmul(q * self.scale, k.transpose(-1, -2)) + bias, dim=-1)  # [B, nh, A, N]
        att = maybe_dropout(att, self.p, self.training)
        m = torch.matmul(att, v).transpose(1, 2).reshape(B, A, D)  # [B, A, D]
        return h + self.update(torch.cat([h, m], dim=-1)), m
