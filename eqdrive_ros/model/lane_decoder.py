"""Lane decoder: the focal agent's H futures decoded along its lane candidates in frame F.

Frame F (frame.py) rotates and translates with the scene, so anything computed from
coordinates expressed in F and mapped back is equivariant by construction: this module
may use ordinary MLPs with biases on F coordinates (DESIGN §2 forbids that only in the
map frame).

Per mode h (shapes: H modes, B scenes, N = 1 + L lane tokens, T = T_out steps):

1. (``lane_pairing``) every candidate's points from the projection on, in F, paired with
   the focal agent's own state (its shared-layer G in F and pattern h) by an MLP, then
   max-pooled over the valid candidates (a learned vector when there is none): what an
   MLP given the same lanes does best (DESIGN §3);
   mode feature z_h = MLP([G_h of the focal agent in F (2C); focal pattern h (D);
   its lane context m (D); the pooled pairs (D)]) + a learned embedding of mode h  -> [H, B, D];
2. lane choice w_h = softmax over the valid tokens of q(z_h) . k(key_n) -> [H, B, N], the
   keys being the paired candidates (the learned "no lane" token for n = 0)
   (token 0, "no lane", stands for straight ahead along F's x axis);
3. progress along the path s_h(t) = cumsum softplus_beta(v0 + dv_h(t)) -> [H, B, T]
   (v0 = the focal agent's constant-velocity speed: at initialisation every mode keeps
   its speed; softplus keeps the progress monotone; a sharp softplus (beta = 100 per
   model unit) is ~identity for moving agents yet keeps a gradient of 1/2 at a
   standstill -- the inverse-softplus form tried first left starting cars at 5.8 m
   minFDE against the MLP's 4.2 m);
4. anchor_h(t) = sum_n w_hn P_n(s_h(t)): P_n is candidate n sampled at arc length
   s_h(t) past the agent's projection (linear interpolation of its K points, so the
   gradient reaches s), minus the agent's lateral offset from it fading out over the
   horizon; P_0(s) = (s, 0);
5. traj_h = anchor_h + residual_h (a small MLP head) -> [H, B, T, 2] in F, model units.

A lane-following forecaster is thus the decoder's starting point; what it learns is
which lane, how fast, and the deviation from the centerline.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import EqDriveConfig
from .lane_pairing import pair_candidates, pairing_layers
from .layers import GroupMLP


class FocalLaneDecoder(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        H, D, C, T = cfg.num_modes, cfg.hidden, cfg.channels, cfg.t_out
        self.H, self.T = H, T
        self.origin_index = cfg.lane_origin_index
        self.spacing = cfg.lane_spacing_m / cfg.scale  # model units between candidate points
        self.beta = cfg.lane_progress_beta
        self.mode_embed = nn.Parameter(torch.randn(H, 1, D) * (D ** -0.5))
        self.pairing = cfg.lane_pairing
        n_body = 2 * C + 2 * D
        if self.pairing:  # every candidate paired with the agent's own state, then max-pooled
            self.pair_index, self.pair, self.no_pair = pairing_layers(cfg)
            n_body += D
        self.body = GroupMLP(1, (n_body, cfg.lane_decoder_hidden, D), dropout=cfg.dropout,
                             final_act=True, act=cfg.activation)
        self.q = nn.Linear(D, D)
        self.k = nn.Linear(D, D)
        self.att_scale = D ** -0.5
        self.progress = nn.Linear(D, T)
        self.residual = nn.Linear(D, 2 * T)
        with torch.no_grad():  # start as lane following at constant speed
            for lin in (self.progress, self.residual):
                lin.weight.mul_(cfg.decoder_out_gain)
                lin.bias.zero_()
        self.register_buffer("fade", 1.0 - torch.arange(1, T + 1, dtype=torch.float32) / T, persistent=False)

    def forward(self, g_focal: Tensor, g_shared: Tensor, h_focal: Tensor, m_focal: Tensor, tokens: Tensor,
                valid: Tensor, lanes_f: Tensor, speed: Tensor) -> Tensor:
        """g_focal: [H, B, 2C] focal G of each mode in F; g_shared: [B, 2C] focal G after the
        shared layers in F; h_focal, m_focal: [B, D]; tokens: [B, N, D], valid: [B, N]
        (N = 1 + L); lanes_f: [B, L, K, 2] candidates in F, model units (invalid ones
        zeroed); speed: [B] focal CV speed, model units per step.
        Returns the focal futures [H, B, T, 2] in F, model units."""
        H, T = self.H, self.T
        B, L, K, _ = lanes_f.shape
        parts = [h_focal, m_focal]
        keys = tokens
        if self.pairing:
            # 1a. each candidate (from the projection on) with the agent's state -> max-pool
            lane_valid = valid[:, 1:]  # [B, L]
            cand, pooled = pair_candidates(self.pair, self.no_pair, self.pair_index, g_shared, h_focal, lanes_f,
                                           lane_valid)  # [B, L, D], [B, D]
            parts.append(pooled)
            keys = torch.cat([tokens[:, :1], cand], dim=1)  # [B, N, D]
        ctx = torch.cat(parts, dim=-1).unsqueeze(0).expand(H, B, -1)  # [H, B, 2D (+ D)]
        z = self.body(torch.cat([g_focal, ctx], dim=-1)) + self.mode_embed  # [H, B, D]
        # 2. lane choice per mode
        logits = torch.einsum("hbd,bnd->hbn", self.q(z), self.k(keys)) * self.att_scale
        logits = logits.masked_fill(~valid.unsqueeze(0), float("-inf"))
        w = torch.softmax(logits, dim=-1)  # [H, B, N]
        # 3. progress along the path (model units), monotone: per-step speed softplus_beta(v0 + dv)
        # (beta large: ~v0 + dv while positive, a gradient of 1/2 at a standstill, so a
        # waiting car can learn to start; never overflows)
        step = F.softplus(speed[None, :, None] + self.progress(z), beta=self.beta)  # [H, B, T]
        s = torch.cumsum(step, dim=-1)  # [H, B, T]
        straight = torch.stack([s, torch.zeros_like(s)], dim=-1)  # [H, B, T, 2] token 0: straight on
        if L == 0:
            return straight + self.residual(z).view(H, B, 2, T).transpose(-1, -2)
        # 4. anchors: every candidate sampled at s (linear interpolation over its K points)
        u = (self.origin_index + s / self.spacing).clamp_min(0.0)  # [H, B, T] fractional index
        i0 = u.detach().floor().clamp_(max=K - 2).long()
        frac = (u - i0).unsqueeze(2).unsqueeze(-1)  # [H, B, 1, T, 1]; > 1 past the end: straight on
        flat = lanes_f.reshape(B * L * K, 2)
        base_idx = (torch.arange(B * L, device=lanes_f.device) * K).view(1, B, L, 1)
        idx = base_idx + i0.unsqueeze(2)  # [H, B, L, T]
        p0 = flat[idx]  # [H, B, L, T, 2]
        p1 = flat[idx + 1]
        pts = torch.lerp(p0, p1, frac)
        offset = lanes_f[:, :, self.origin_index]  # [B, L, 2] projection point = lateral offset
        pts = pts - offset[None, :, :, None, :] * self.fade.to(pts.dtype)[None, None, None, :, None]
        cand = torch.cat([straight.unsqueeze(2), pts], dim=2)  # [H, B, N, T, 2]
        anchor = torch.einsum("hbn,hbntc->hbtc", w, cand)  # [H, B, T, 2]
        # 5. residual
        res = self.residual(z).view(H, B, 2, T).transpose(-1, -2)  # [H, B, T, 2]
        return anchor + res
