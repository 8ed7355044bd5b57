"""Small building blocks shared by the model stages.

Layout conventions used throughout ``eqdrive_ros.model``:

* ``M`` is a group axis in front of the batch: ``M = 1`` for shared layers, ``M = H``
  (number of modes) for the per-mode heads, whose weights are stacked so that the six
  heads run as ONE batched matmul (no Python loop over modes). A tensor with ``M = 1``
  broadcasts against ``M = H`` weights.
* Equivariant features are stored xy-major as ``[M, 2, B, A, C]``: the xy axis sits
  before the batch, so a bias-free map over channels is a plain matmul on the last axis
  (it commutes with any rotation acting on the xy axis), and multiplying by an
  invariant ``[M, 1, B, A, C]`` broadcasts over an outer axis only (contiguous inner
  loops; a size-2 axis next to the channels made such products several times slower).
* Norms over xy are ``(v * v).sum(dim).clamp_min(eps).sqrt()``: ``torch.linalg.vector_norm``
  over a size-2 axis was 105 of 135 ms of a forward pass on this CPU (DESIGN §6).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


_VIEW_NORM_MIN_NUMEL = 1 << 15  # performance switch only (same result either way)


def squared_norm(v: Tensor, dim: int = -1, keepdim: bool = False) -> Tensor:
    """Squared Euclidean norm over ``dim``. For a size-2 axis (xy) of a large tensor this is
    ``x*x + y*y`` on views: a reduction over a size-2 innermost axis is ~4x slower here
    (small tensors: the plain two-op form, fewer ops)."""
    if v.shape[dim] == 2 and v.numel() >= _VIEW_NORM_MIN_NUMEL:
        a, b = v.unbind(dim)
        out = torch.addcmul(a * a, b, b)
        return out.unsqueeze(dim) if keepdim else out
    return (v * v).sum(dim, keepdim=keepdim)


def safe_norm(v: Tensor, eps: float, dim: int = -1, keepdim: bool = False) -> Tensor:
    """Euclidean norm over ``dim`` with a clamped square (finite gradient at 0):
    ``(v*v).sum(dim).clamp_min(eps).sqrt()`` -- never ``torch.linalg.vector_norm`` (DESIGN §6)."""
    return squared_norm(v, dim, keepdim).clamp_min(eps).sqrt()


class GroupLinear(nn.Module):
    """``M`` independent linear maps ``x[m] @ W[m] + b[m]`` over the last axis.

    * ``groups == 1``: an ordinary linear layer (``weight`` [out, in] as in ``nn.Linear``,
      ``F.linear``: one op for any number of leading axes).
    * ``groups > 1``: ``weight`` [in, M, out], ``bias`` [M, 1, out]. Input ``[M, *, in]``:
      one ``bmm`` over the stacked weights; input ``[1, *, in]`` shared by all groups
      (e.g. the first per-mode layer after the shared backbone): ONE matmul against the
      weights laid side by side, ``[N, in] @ [in, M*out]``. Output ``[M, *, out]``.
    """

    def __init__(self, groups: int, in_features: int, out_features: int, bias: bool = True,
                 init: str = "default", gain: float = 1.0) -> None:
        super().__init__()
        self.groups, self.in_features, self.out_features = groups, in_features, out_features
        if groups == 1:
            self.weight = nn.Parameter(torch.empty(out_features, in_features))
            self.bias = nn.Parameter(torch.empty(out_features)) if bias else None
        else:
            self.weight = nn.Parameter(torch.empty(in_features, groups, out_features))
            self.bias = nn.Parameter(torch.empty(groups, 1, out_features)) if bias else None
        self.reset_parameters(init, gain)

    def group_weight(self, m: int) -> Tensor:
        """Weight of group ``m`` as [in, out] (a view)."""
        return self.weight.t() if self.groups == 1 else self.weight[:, m]

    def reset_parameters(self, init: str = "default", gain: float = 1.0) -> None:
        bound = 1.0 / math.sqrt(self.in_features) if self.in_features else 0.0
        with torch.no_grad():
            if init == "orthogonal":
                for m in range(self.groups):
                    nn.init.orthogonal_(self.group_weight(m), gain=gain)  # norm preserving
            elif init == "default":  # nn.Linear's kaiming-uniform(a=sqrt(5)) == U(-1/sqrt(in), 1/sqrt(in))
                self.weight.uniform_(-bound * gain, bound * gain)
            else:
                raise ValueError(f"unknown init {init!r}")
            if self.bias is not None:
                self.bias.uniform_(-bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        if self.groups == 1:
            return F.linear(x, self.weight, self.bias)
        M, n_in, n_out = self.groups, self.in_features, self.out_features
        lead = x.shape[1:-1]
        if x.shape[0] == 1:  # shared input: [N, in] @ [in, M*out]
            y = torch.mm(x.reshape(-1, n_in), self.weight.view(n_in, M * n_out))
            y = y.view(-1, M, n_out).transpose(0, 1)  # [M, N, out] (mode-minor memory)
            if self.bias is not None:
                y = y + self.bias
        else:
            w = self.weight.transpose(0, 1)  # [M, in, out] view
            x2 = x.reshape(M, -1, n_in)
            y = torch.bmm(x2, w) if self.bias is None else torch.baddbmm(self.bias, x2, w)
        return y.reshape((M,) + tuple(lead) + (n_out,))

    def accumulate(self, x: Tensor, out: Tensor) -> Tensor:
        """``out + self(x)`` (``out`` broadcastable to the result). For one group and a
        contiguous ``out`` of the result's shape the matmul accumulates into ``out`` in
        place (no extra pass over the result)."""
        if self.groups == 1 and self.bias is None and out.is_contiguous() and out.shape[:-1] == x.shape[:-1]:
            out.view(-1, self.out_features).addmm_(x.reshape(-1, self.in_features), self.weight.t())
            return out
        return self(x).add_(out) if out.shape == x.shape[:-1] + (self.out_features,) else self(x) + out

    def extra_repr(self) -> str:
        return (f"groups={self.groups}, in_features={self.in_features}, "
                f"out_features={self.out_features}, bias={self.bias is not None}")


class GroupMLP(nn.Module):
    """Grouped MLP on invariant features: Linear -> act -> Dropout -> ... -> Linear [-> act].

    ``dims = (in, hidden..., out)``; ``final_act`` applies the activation after the last layer.
    """

    def __init__(self, groups: int, dims: tuple[int, ...], dropout: float = 0.0,
                 final_act: bool = False, last_gain: float = 1.0, act: str = "silu") -> None:
        super().__init__()
        self.act = activation(act)
        if len(dims) < 2:
            raise ValueError("GroupMLP needs at least (in, out) dims")
        self.layers = nn.ModuleList(
            GroupLinear(groups, dims[i], dims[i + 1], gain=(last_gain if i == len(dims) - 2 else 1.0))
            for i in range(len(dims) - 1)
        )
        self.p = float(dropout)
        self.final_act = final_act

    def forward(self, x: Tensor) -> Tensor:
        n = len(self.layers)
        drop = self.training and self.p > 0
        inplace = not torch.is_grad_enabled()
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < n - 1 or self.final_act:
                x = self.act(x, inplace=True) if inplace else self.act(x)
                if drop and i < n - 1:
                    x = F.dropout(x, self.p, True)
        return x


def masked_mean_vectors(G: Tensor, agent_weight: Tensor) -> Tensor:
    """Mean of equivariant features over valid agents and channels.

    G: [M, 2, B, A, C]; agent_weight: [B, A] (valid / number valid, rows sum to 1).
    Returns [M, 2, B, 1, 1] (a translation-like vector per scene, EqMotion's ``x_mean``).
    The channel mean comes first: one read of G and tiny tensors afterwards.
    """
    return (G.mean(-1) * agent_weight).sum(-1)[..., None, None]


def _gelu(x: Tensor, inplace: bool = False) -> Tensor:
    return nn.functional.gelu(x)


def maybe_dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """Dropout without a module call (and without any op at all in eval mode)."""
    return F.dropout(x, p, True) if training and p > 0 else x


ACTIVATIONS = {  # all accept (x, inplace=False)
    "silu": nn.functional.silu,
    "hardswish": nn.functional.hardswish,
    "relu": nn.functional.relu,
    "gelu": _gelu,
}


def activation(name: str):
    """Activation function of the invariant MLPs by name (``EqDriveConfig.activation``)."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(ACTIVATIONS)}") from None
