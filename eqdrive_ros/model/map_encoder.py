"""Map encoder: lane candidates in the focal frame F -> invariant lane tokens.

Each lane (every ``lane_token_stride``-th of its K points -- centerlines are smooth --
in F, model units; invariant because F rotates with the scene) is flattened and embedded
by an MLP into a token. A learned "no map" token is always prepended and always valid,
so the attention never sees an all-masked row (no NaN) and a scene without lanes still
yields a well-defined m. 1-2 pre-norm self-attention layers (optional feed-forward,
``map_ffn``) over the tokens with a key-padding mask and NO positional encoding over
lane index (lanes are a set); LayerNorm. The tokens (learned token first) go to the
agent-conditioned lane attention (lane_attention.py) and the lane decoder
(lane_decoder.py); permuting lanes permutes tokens and nothing else.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import EqDriveConfig
from .layers import GroupMLP, maybe_dropout


class LaneSelfAttention(nn.Module):
    """Pre-norm transformer block on lane tokens with a key-padding mask (attention by
    two small matmuls: for ~11 tokens this is faster here than scaled_dot_product_attention)."""

    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        d = cfg.hidden
        self.heads = cfg.map_heads
        self.scale = (d // cfg.map_heads) ** -0.5
        self.norm1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        # feed-forward block (map_ffn = 0: attention only)
        self.norm2 = nn.LayerNorm(d) if cfg.map_ffn > 0 else None
        self.ffn = GroupMLP(1, (d, cfg.map_ffn, d), dropout=cfg.dropout, act=cfg.activation) if cfg.map_ffn > 0 else None
        self.p = cfg.dropout

    def forward(self, x: Tensor, key_bias: Tensor) -> Tensor:
        """x: [B, N, D]; key_bias: [B, 1, 1, N] 0 for valid keys, -inf for padding (at least
        one valid key per row). Returns [B, N, D]."""
        B, N, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, N, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        # q, k, v: [B, heads, N, D/heads]
        att = torch.softmax(torch.matmul(q * self.scale, k.transpose(-1, -2)) + key_bias, dim=-1)
        p, tr = self.p, self.training
        att = torch.matmul(maybe_dropout(att, p, tr), v)  # [B, heads, N, D/heads]
        x = x + maybe_dropout(self.proj(att.transpose(1, 2).reshape(B, N, D)), p, tr)
        if self.ffn is None:
            return x
        return x + maybe_dropout(self.ffn(self.norm2(x)), p, tr)


class MapEncoder(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        d = cfg.hidden
        self.lane_points = cfg.lane_points
        self.stride = cfg.lane_token_stride
        n_points = len(range(0, cfg.lane_points, cfg.lane_token_stride))
        self.embed = GroupMLP(1, (2 * n_points, cfg.map_embed_hidden, d), dropout=cfg.dropout, act=cfg.activation)
        self.no_map = nn.Parameter(torch.randn(1, 1, d) * (d ** -0.5))
        self.layers = nn.ModuleList(LaneSelfAttention(cfg) for _ in range(cfg.map_layers))
        self.norm = nn.LayerNorm(d)

    def forward(self, lanes_f: Tensor, lane_mask: Tensor) -> tuple[Tensor, Tensor]:
        """lanes_f: [B, L, K, 2] in frame F, model units (invalid lanes zeroed); lane_mask:
        [B, L] bool. Returns tokens [B, 1 + L, D] (token 0 = the learned "no lane" token)
        and their validity [B, 1 + L] (token 0 always valid)."""
        B, L, K, _ = lanes_f.shape
        if K != self.lane_points:
            raise ValueError(f"lanes have {K} points, the model was built for lane_points={self.lane_points}")
        pts = lanes_f[:, :, ::self.stride] if self.stride > 1 else lanes_f  # every stride-th point
        tokens = self.embed(pts.transpose(-1, -2).reshape(B, L, 2 * pts.shape[2]))  # [B, L, D], [x'_1.., y'_1..]
        x = torch.cat([self.no_map.expand(B, 1, -1), tokens], dim=1)  # [B, 1 + L, D]
        valid = F.pad(lane_mask, (1, 0), value=True)  # [B, 1 + L], the learned token always valid
        key_bias = torch.where(valid, 0.0, float("-inf")).to(x.dtype)[:, None, None, :]  # [B, 1, 1, 1 + L]
        for layer in self.layers:
            x = layer(x, key_bias)
        return torch.where(valid.unsqueeze(-1), self.norm(x), 0.0), valid
