"""Probability head: the focal agent's H predicted trajectories, DETACHED (no gradient
into the backbone), expressed in frame F (hence invariant), flattened H*T_out*2 -> MLP ->
H logits. Optionally (``prob_context``) the detached focal pattern h is appended.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .layers import GroupMLP


class ProbabilityHead(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        self.use_context = cfg.prob_context
        n_in = cfg.num_modes * cfg.t_out * 2 + (cfg.hidden if cfg.prob_context else 0)
        self.mlp = GroupMLP(1, (n_in, cfg.prob_hidden, cfg.prob_hidden, cfg.num_modes), dropout=cfg.dropout,
                            act=cfg.activation)

    def forward(self, focal_traj: Tensor, heading: Tensor, focal_h: Tensor | None = None) -> Tensor:
        """focal_traj: [H, 2, B, T_out] (xy-major) model units relative to the focal last
        position; heading: [B, 2] unit (frame F); focal_h: [B, D] or None. Returns logits [B, H]."""
        H, _, B, T = focal_traj.shape
        p = focal_traj.detach()
        c, s = heading.detach().t().unsqueeze(-1)  # [B, 1] each
        x, y = p.unbind(1)  # [H, B, T]
        xy = torch.cat([torch.addcmul(c * x, s, y), torch.addcmul(c * y, s, x, value=-1.0)], dim=-1)  # [H, B, 2T]
        x = xy.transpose(0, 1).reshape(B, H * 2 * T)  # per mode [x'_1..x'_T, y'_1..y'_T]
        if self.use_context:
            if focal_h is None:
                raise ValueError("prob_context=True needs the focal pattern")
            x = torch.cat([x, focal_h.detach()], dim=-1)
        return self.mlp(x)
