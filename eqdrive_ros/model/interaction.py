"""Interaction reasoning (EqMotion, run once): soft relation categories c_ij.

From channel-wise distances between agents' [G0; V0] (invariant): edge layer
e_ij = act(W [h_i, h_j, dist_ij]), node update h_i' = MLP([h_i, sum_j m_ij e_ij]), then
c_ij = softmax(MLP([h_i', h_j', dist_ij]) / tau) over K_rel categories. (EqMotion also
passes the distances through a 2C -> D -> 2C MLP first and uses two edge layers; one
layer each here -- this module runs on B x A^2 rows and costs ~10 % of the forward.)

Concatenations [h_i, h_j, x_ij] feeding a linear layer are factorised as
W_i h_i + W_j h_j + W_x x_ij: the agent parts are computed once per agent, not per pair
(the same function, fewer FLOPs); the two pair parts share one matmul.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .feature_layer import pair_distances
from .layers import GroupMLP, activation, maybe_dropout


class InteractionReasoning(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        d, c = cfg.hidden, cfg.channels
        self.d = d
        self.eps = cfg.eps_norm
        self.tau = cfg.relation_temperature
        self.act = activation(cfg.activation)
        # pair parts of the edge layer and of the category layer, on [|G_i - G_j|; |V_i - V_j|]
        self.pair_g = nn.Linear(c, 2 * d)
        self.pair_v = nn.Linear(c, 2 * d, bias=False)
        self.edge_node = nn.Linear(d, 2 * d, bias=False)  # W_i h_i, W_j h_j
        self.node_mlp = GroupMLP(1, (2 * d, d, d), dropout=cfg.dropout, final_act=True, act=cfg.activation)
        self.cat_node = nn.Linear(d, 2 * d, bias=False)  # on the updated node features
        self.cat_out = nn.Linear(d, cfg.num_relations)
        self.p = cfg.dropout

    def forward(self, h: Tensor, g_pairs: tuple[Tensor, Tensor], V: Tensor, pair_mask: Tensor) -> Tensor:
        """h: [B, A, D]; g_pairs: (difference, distance) of G0 from ``pair_distances``
        ([2, B, A, A, C], [B, A, A, C]); V: [2, B, A, C] (V0);
        pair_mask: [B, A, A] float (1 = distinct valid agents).
        Returns c: [B, A, A, K_rel] (rows sum to 1; meaningless where pair_mask is 0)."""
        act = self.act
        v_dist = pair_distances(V, self.eps)[1]  # [B, A, A, C]
        pe, pc = self.pair_g(g_pairs[1]).add_(self.pair_v(v_dist)).split(self.d, dim=-1)  # [B, A, A, D] each
        hi, hj = self.edge_node(h).split(self.d, dim=-1)  # [B, A, D] each
        e = act(pe + hi.unsqueeze(2) + hj.unsqueeze(1))  # edge message [B, A, A, D]
        agg = (maybe_dropout(e, self.p, self.training) * pair_mask.unsqueeze(-1)).sum(2)  # [B, A, D]
        n = self.node_mlp(torch.cat([h, agg], dim=-1))  # [B, A, D]
        ni, nj = self.cat_node(n).split(self.d, dim=-1)
        logits = self.cat_out(maybe_dropout(act(pc + ni.unsqueeze(2) + nj.unsqueeze(1)), self.p, self.training))  # [B, A, A, K]
        return torch.softmax(logits / self.tau, dim=-1)
