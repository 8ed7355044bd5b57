"""Per-mode equivariant decoders, batched over modes (stacked weights, one matmul each).

For mode h: Y = G_h - mean G_h (G_h ends with the head layer's equivariant
nonlinearity); ``decoder_layers`` further nonlinearities (their q = W_q Y is a bias-free
C->C map, k = W_k Y the learned direction; default 0: EqMotion decodes linearly, and each
costs ~1.3 ms of a batch-64 forward here); a bias-free C->T_out map giving the DCT
coefficients of the future (model units), composed with the inverse (orthonormal) DCT
into one matmul. With ``cv_residual`` the result is a residual added to the
constant-velocity extrapolation; otherwise (EqMotion) the mean of G is added back (as a
position, at every step) and the trajectory is relative to the backbone centre.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .feature_layer import EquivariantNonlinearity
from .features import dct_matrix
from .layers import GroupLinear, masked_mean_vectors


class ModeDecoder(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        H, c = cfg.num_modes, cfg.channels
        self.cv_residual = cfg.cv_residual
        self.nonlins = nn.ModuleList(
            EquivariantNonlinearity(H, c, cfg.eps_nonlinearity, subtract_mean=False,
                                    shared_direction=cfg.head_nonlinearity_shared_direction)
            for _ in range(cfg.decoder_layers))
        self.out = GroupLinear(H, c, cfg.t_out, bias=False, gain=cfg.decoder_out_gain)
        self.register_buffer("idct", dct_matrix(cfg.t_out), persistent=False)  # [T_out(k), T_out(t)]

    def forward(self, G: Tensor, agent_weight: Tensor) -> Tensor:
        """G: [H or 1, 2, B, A, C] -> future [H, 2, B, A, T_out] (model units; residual
        w.r.t. CV if cv_residual, else relative to the backbone centre)."""
        mean = masked_mean_vectors(G, agent_weight)  # [H, 2, B, 1, 1]
        Y = G - mean
        for nl in self.nonlins:
            Y = nl(Y, agent_weight)
        # DCT coefficients coef = Y W_out, positions x_t = sum_k coef_k D[k, t]: one matmul
        # with the composed map W_out D (the coefficients are never materialised)
        H, n_in, n_out = self.out.groups, self.out.in_features, self.out.out_features
        w = torch.matmul(self.out.weight.transpose(0, 1), self.idct)  # [H, C, T_out]
        if Y.shape[0] == 1:  # shared input (no per-mode layer before the decoder)
            Y = Y.expand(H, *Y.shape[1:])
        traj = torch.bmm(Y.reshape(H, -1, n_in), w).view(Y.shape[:-1] + (n_out,))  # [H, 2, B, A, T_out]
        return traj if self.cv_residual else traj + mean  # mean added back as a position
