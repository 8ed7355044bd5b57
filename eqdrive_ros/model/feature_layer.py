"""EqMotion feature-learning layer and the equivariant (vector-neuron) nonlinearity.

One :class:`FeatureLayer` with ``groups = M`` holds M independent layers with stacked
weights: ``M = 1`` for the shared backbone, ``M = H`` for the per-mode heads, which
then run as one batched computation (no Python loop over modes). Tensors (``layers.py``):

* h: [M, B, A, D] invariant patterns;  G: [M, 2, B, A, C] equivariant geometry (xy-major);
* V0: [1, 2, B, A, C] equivariant velocity features (shared by every layer);
* edges on the full grid [M, B, A(i), A(j), *] (receiver i, sender j); self-pairs and
  pairs with a padded agent are zeroed by the pair mask (broadcast adds and sums are
  cheaper here than gathers over an i != j pair list, and so is their backward);
* per-forward constants in :class:`LayerContext`.

Every map on G is bias-free, acts on the channel axis only and is applied to G - mean G
(the mean added back where the design says so), so the layer commutes with rotations;
translations were removed before the backbone. Per layer:

1. channel-wise distances |G_i - G_j| (the difference is materialised ONCE and reused
   in 5.; the first layer reuses those of G0 computed for the interaction module);
2. edge message e_ij = act(W [h_i, h_j, |G_i - G_j|] + b) (one layer; EqMotion's second
   edge layer is linear and absorbed into the node MLP);
3. f_ij: relation-weighted MLPs of the same invariants, sum_k m_ij c_ijk W2_k act(W1_k [..]);
   the first layers of the message and of the K_rel relation MLPs are one fused matmul
   (EqMotion's trailing factor MLP is dropped: per-mode edge tensors are
   [H, B, A, A, *] and bytes moved over them dominate the forward on this CPU);
4. inner-agent attention  G_i += act(W h_i) * (G_i - mean G);
5. equivariant aggregation G_i += sum_j m_ij f_ij * (G_i - G_j);
6. velocity injection G += W V0;
7. equivariant nonlinearity;
8. residual pattern update h_i += MLP([h_i, sum_j m_ij e_ij]) (skipped in the last layer).

In-place ops are used where autograd allows (activations in-place only without grad):
fewer fresh multi-MB tensors per layer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .layers import GroupLinear, GroupMLP, activation, masked_mean_vectors, maybe_dropout


def _inplace_ok() -> bool:
    """In-place activations are only safe without autograd (their backward needs the input)."""
    return not torch.is_grad_enabled()


@dataclass
class LayerContext:
    """Per-forward tensors shared by every feature layer (computed once)."""

    V0: Tensor  # [1, 2, B, A, C] equivariant velocity features
    pair_mask: Tensor  # [1, B, A, A, 1] float, 1 for distinct valid agents
    rel: Tensor  # [B, A, A, K_rel] relation categories
    agent_weight: Tensor  # [B, A] valid / number valid (masked means over agents)
    _rel_rep: dict[int, Tensor] = field(default_factory=dict)

    def rel_rep(self, r: int) -> Tensor:
        """Relation weights repeated over each relation's ``r`` hidden units and multiplied
        by the pair mask [B, A, A, K * r]: the (bias-free) relation output layer then
        yields f_ij = 0 exactly for self-pairs and padded agents."""
        if r not in self._rel_rep:
            self._rel_rep[r] = self.rel.repeat_interleave(r, dim=-1) * self.pair_mask[0]
        return self._rel_rep[r]


_PAIR_SUM_MAX_LOOP = 8  # performance switch only: above this many agents, one product + sum


def weighted_pair_sum(w: Tensor, x: Tensor) -> Tensor:
    """sum_j w[..., j, :] * x[..., j, :] (broadcasting), i.e. ``(w * x).sum(-2)`` without
    materialising the [.., A, A, C] product (accumulated over the A neighbours; about
    2x faster here for the [H, 2, B, A, A, C] aggregation of the heads)."""
    n = w.shape[-2]
    if n == 0 or n > _PAIR_SUM_MAX_LOOP or (torch.is_grad_enabled() and (w.requires_grad or x.requires_grad)):
        return (w * x).sum(-2)
    ws, xs = w.unbind(-2), x.unbind(-2)
    acc = ws[0] * xs[0]
    for a, b in zip(ws[1:], xs[1:]):
        acc.addcmul_(a, b)
    return acc


def pair_distances(G: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """G [..., 2, B, A, C] -> (G_i - G_j [..., 2, B, A, A, C], |G_i - G_j| per channel [..., B, A, A, C])."""
    diff = G.unsqueeze(-2) - G.unsqueeze(-3)
    return diff, (diff * diff).sum(-5).clamp_(min=eps).sqrt_()


class EquivariantNonlinearity(nn.Module):
    """Vector-neuron ReLU: q = W_q Y, k = W_k Y (bias-free, channel maps); where q.k < 0
    the component of q along k is projected out: q - (q.k / (|k|^2 + eps)) k.

    ``shared_direction``: one learned direction per agent (W_k: C -> 1, the Vector Neurons
    "shared" variant) instead of one per channel (EqMotion: C -> C); half the matmul.
    Input/Output [M, 2, B, A, C]. With ``subtract_mean`` the masked mean over agents and
    channels is removed first and added back afterwards (EqMotion ``non_linear``).
    """

    def __init__(self, groups: int, channels: int, eps: float, subtract_mean: bool = True,
                 shared_direction: bool = False) -> None:
        super().__init__()
        self.channels = channels
        self.eps = eps
        self.subtract_mean = subtract_mean
        self.n_dir = 1 if shared_direction else channels
        self.qk = GroupLinear(groups, channels, channels + self.n_dir, bias=False)
        with torch.no_grad():  # W_q orthogonal: the nonlinearity starts norm-preserving
            for m in range(groups):
                nn.init.orthogonal_(self.qk.group_weight(m)[:, :channels])

    def forward(self, G: Tensor, agent_weight: Tensor) -> Tensor:
        mean = masked_mean_vectors(G, agent_weight) if self.subtract_mean else None  # [M, 2, B, 1, 1]
        q, k = self.qk(G - mean if mean is not None else G).split([self.channels, self.n_dir], dim=-1)
        # q: [M, 2, B, A, C], k: [M, 2, B, A, C or 1]
        dot = (q * k).sum(1, keepdim=True)  # [M, 1, B, A, C] invariant
        k_sq = (k * k).sum(1, keepdim=True).add_(self.eps)
        out = torch.addcmul(q, dot.clamp_(max=0.0).div_(k_sq), k, value=-1.0)  # q - (q.k)_-/(|k|^2+eps) k
        return out.add_(mean) if mean is not None else out


class FeatureLayer(nn.Module):
    """``groups`` stacked EqMotion feature-learning layers.

    Widths: ``edge_hidden`` E (message part of the first edge layer), ``relation_hidden``
    R per relation (K_rel * R relation units in the same first layer), ``node_hidden``.
    The shared backbone (M = 1) is wide, the per-mode heads (M = H) are narrower: their
    edge tensors are [H, B, A, A, *] and this CPU is memory-bandwidth bound on them.
    ``update_pattern=False`` (the last layer before the decoder, whose h nobody reads)
    drops the message and the node MLP -- dead computation otherwise.
    ``share_pair_layer`` (per-mode heads): the first, pair-level layer of the edge /
    relation MLPs has ONE set of weights for all groups. After the shared backbone the
    heads' inputs are identical, so that layer then runs once instead of H times; each
    mode keeps its own relation output layer (f_ij), attention, velocity map and
    nonlinearity.
    """

    def __init__(self, cfg: EqDriveConfig, groups: int, edge_hidden: int, relation_hidden: int,
                 node_hidden: int, update_pattern: bool = True, share_pair_layer: bool = False) -> None:
        super().__init__()
        d, c = cfg.hidden, cfg.channels
        self.groups = groups
        self.update_pattern = update_pattern
        self.d, self.c = d, c
        self.e = edge_hidden if update_pattern else 0
        self.k_rel, self.r_hidden = cfg.num_relations, relation_hidden
        self.kr = self.k_rel * relation_hidden
        self.eps = cfg.eps_norm
        self.act = activation(cfg.activation)
        self.width = self.e + self.kr
        pair_groups = 1 if share_pair_layer else groups
        self.shared_pair = pair_groups != groups
        # agent parts of the first edge / relation layer on [h_i, h_j, |G_i - G_j|]
        # (W_i h_i + b, W_j h_j) and the inner-attention logits (one matmul on h if not shared)
        if self.shared_pair:
            self.node_in = GroupLinear(pair_groups, d, 2 * self.width)
            self.att = GroupLinear(groups, d, c)
        else:
            self.node_in = GroupLinear(groups, d, 2 * self.width + c)
        # pair part W_d |G_i - G_j| of the same first layer
        self.pair_dist = GroupLinear(pair_groups, c, self.width, bias=False)
        # last layers of the relation MLPs; input pre-scaled by c_ijk => sum_k c_ijk W_k a_k
        self.rel_out = GroupLinear(groups, self.kr, c, bias=False)
        self.vel = GroupLinear(groups, c, c, bias=False)
        shared_dir = cfg.head_nonlinearity_shared_direction if groups > 1 else cfg.nonlinearity_shared_direction
        self.nonlin = EquivariantNonlinearity(groups, c, cfg.eps_nonlinearity, shared_direction=shared_dir)
        if update_pattern:
            self.node_mlp = GroupMLP(groups, (d + self.e, node_hidden, d), dropout=cfg.dropout, act=cfg.activation)
        self.p = cfg.dropout

    def forward(self, h: Tensor, G: Tensor, ctx: LayerContext,
                pairs: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """h: [M', B, A, D], G: [M', 2, B, A, C] with M' in {1, M}; ``pairs``: the
        (difference, distance) of G if already known (the first layer reuses those of G0
        computed for the interaction module).
        Returns h [M, B, A, D] (the input h if update_pattern is False), G [M, 2, B, A, C]."""
        inplace = _inplace_ok()
        act = self.act
        pm = ctx.pair_mask  # [1, B, A, A, 1]

        # 1. channel-wise distances; the difference is materialised once, reused in 5.
        if pairs is None:
            pairs = pair_distances(G, self.eps)
        diff, dist = pairs  # [M', 2, B, A(i), A(j), C], [M', B, A, A, C]

        # 2./3. first layer of the edge / relation MLPs, inner-attention logits
        if self.shared_pair:
            hi, hj = self.node_in(h).split(self.width, dim=-1)  # [M', B, A, E + KR]
            att = self.att(h)  # [M, B, A, C]
        else:
            hi, hj, att = self.node_in(h).split([self.width, self.width, self.c], dim=-1)  # [M, B, A, *]
        z = self.pair_dist.accumulate(dist, hi.unsqueeze(3) + hj.unsqueeze(2))  # [M or M', B, A, A, E + KR]
        z = maybe_dropout(act(z, inplace=True) if inplace else act(z), self.p, self.training)
        msg, a = z.split([self.e, self.kr], dim=-1)  # message [.., E], relation hidden [.., KR]
        f = self.rel_out(a * ctx.rel_rep(self.r_hidden))  # [M, B, A, A, C]: sum_k m_ij c_ijk MLP_k

        # 4. inner-agent attention: G_i += sigma(W h_i) * (G_i - mean G)
        if self.groups > 1:  # mode-major memory for att => G (and everything after) too: no copies later
            att = att.contiguous()
        att = act(att)  # [M, B, A, C]; not in place: att is a view of node_in's output, and an
        # in-place write into it exports as a slice_scatter (two transposes of that output in ONNX)
        G = torch.addcmul(G, att.unsqueeze(1), G - masked_mean_vectors(G, ctx.agent_weight))  # [M, 2, B, A, C]
        # 5. equivariant aggregation sum_j m_ij f_ij (G_i - G_j); 6. velocity injection
        G = G.add_(weighted_pair_sum(f.unsqueeze(1), diff)).add_(self.vel(ctx.V0))
        # 7. nonlinearity
        G = self.nonlin(G, ctx.agent_weight)

        # 8. residual pattern update with the message sum_j m_ij msg_ij
        if not self.update_pattern:
            return h, G
        msg_sum = (msg * pm).sum(3)  # [M, B, A, E]
        if h.shape[0] != msg_sum.shape[0]:
            h = h.expand(msg_sum.shape[0], -1, -1, -1)
        return h + self.node_mlp(torch.cat([h, msg_sum], dim=-1)), G
