"""Focal frame F: origin at the focal agent's last position, x axis along its heading.

The heading is built only from vectors that rotate with the scene, so anything expressed
in F (lane tokens, the probability head's input) is exactly SE(2) invariant:

* the focal agent's recent displacement ``d`` (over ``heading_window`` steps);
* for a near-stationary focal agent, the tangent of the nearest lane: tangents of all
  valid lane points, weighted by ``softmax(-distance / T)`` (a soft nearest point, so
  ties -- e.g. a lane's end point shared with its successor's start -- are not broken
  by lane order);
* ``w(|d|) * d/|d| + (1 - w(|d|)) * tangent`` with ``w`` a linear ramp between
  ``heading_stationary_m`` and ``heading_moving_m`` (no jump when a car starts moving);
* if that is (near) zero: ``d`` if non-zero, else the x axis of the input frame (the one
  deterministic, non-equivariant corner: a perfectly static focal agent with no lanes).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .config import EqDriveConfig
from .layers import safe_norm


def lane_tangent(lanes: Tensor, lane_mask: Tensor, cfg: EqDriveConfig) -> Tensor:
    """Soft nearest-lane tangent at the origin.

    lanes: [B, L, K, 2] in METRES relative to the focal agent's last position (invalid
    lanes already zeroed); lane_mask: [B, L]. Interior points k = 1..K-2 with
    central-difference tangents P[k+1] - P[k-1], weighted by softmax(-|P[k]| / T) over
    the valid lanes. Returns the (unnormalised) tangent [B, 2]; zero without lanes.
    """
    B, L, K, _ = lanes.shape
    if L == 0 or K < 3:
        return lanes.new_zeros(B, 2)
    tangent = lanes[:, :, 2:] - lanes[:, :, :-2]  # [B, L, K-2, 2]
    logits = safe_norm(lanes[:, :, 1:-1], cfg.eps_norm)  # [B, L, K-2] distances
    logits = logits.mul_(-1.0 / cfg.lane_tangent_temperature_m)
    has_lane = lane_mask.any(-1, keepdim=True)  # [B, 1]
    # invalid lanes -> -inf; a scene without lanes keeps finite (uniform) weights over zeros
    logits = logits.masked_fill_((~lane_mask & has_lane)[:, :, None], float("-inf")).view(B, -1)
    w = torch.softmax(logits, dim=-1)  # [B, L*(K-2)]
    return torch.bmm(w[:, None], tangent.view(B, -1, 2))[:, 0]  # [B, 2]


def focal_heading(displacement: Tensor, lanes: Tensor | None, lane_mask: Tensor | None,
                  cfg: EqDriveConfig, branch_free: bool = False) -> Tensor:
    """Unit heading u [B, 2] of frame F.

    displacement: [B, 2] the focal agent's recent displacement in METRES;
    lanes / lane_mask as in :func:`lane_tangent` (metres) or None (no map).
    ``branch_free``: the lane tangent of every row, not only of the slow agents that need
    it (the same result; a graph without data-dependent branches, for the ONNX export).
    """
    d = displacement
    d_len = safe_norm(d, cfg.eps_norm, dim=-1, keepdim=True)  # [B, 1]
    d_unit = d / d_len
    lo, hi = cfg.heading_stationary_m, cfg.heading_moving_m
    w = ((d_len - lo) / (hi - lo)).clamp_(0.0, 1.0)  # [B, 1]
    if lanes is not None and lane_mask is not None:
        # the tangent only matters where w < 1 (slow focal agents): compute it there only
        # (lerp with w == 1 returns d_unit exactly, whatever t is)
        need = (w < 1.0).view(-1)  # [B]
        if branch_free or bool(need.all()):
            t = lane_tangent(lanes, lane_mask, cfg)
        else:
            t = torch.zeros_like(d)
            if bool(need.any()):
                rows = need.nonzero().view(-1)
                t = t.index_copy(0, rows, lane_tangent(lanes.index_select(0, rows), lane_mask.index_select(0, rows), cfg))
        t = t / safe_norm(t, cfg.eps_norm, dim=-1, keepdim=True)
        u = torch.lerp(t, d_unit, w)  # w * d_unit + (1 - w) * t
    else:
        u = d_unit
    u_len = safe_norm(u, cfg.eps_norm, dim=-1, keepdim=True)
    x_axis = torch.zeros_like(u)
    x_axis[:, 0] = 1.0
    fallback = torch.where(d_len > cfg.eps_direction, d_unit, x_axis)
    return torch.where(u_len > cfg.eps_direction, u / u_len, fallback)


def translate(p: Tensor, offset: Tensor) -> Tensor:
    """``p + offset`` for points p [B, ..., 2] and one offset per row [B, 2]. In a graph
    export on a flat view (the same values: ONNX Runtime broadcasts over a trailing axis
    of 2 one element at a time, ~20x slower on the lanes [B, L, K, 2] than the flat form,
    which torch in turn runs ~4x slower than its own broadcast)."""
    if not torch.compiler.is_exporting():
        return p + offset.view((p.shape[0],) + (1,) * (p.dim() - 2) + (2,))
    B, n = p.shape[0], math.prod(p.shape[1:-1])
    flat = p.reshape(B, 2 * n)
    return (flat + offset[:, None, :].expand(B, n, 2).reshape(B, 2 * n)).view(p.shape)


def to_frame(p: Tensor, heading: Tensor, scale: float = 1.0) -> Tensor:
    """Rotate points ``p`` [B, ..., 2] (already relative to the frame origin) into the frame
    whose x axis is ``heading`` [B, 2] (unit), times ``scale``. Returns [B, ..., 2]."""
    B = heading.shape[0]
    c, s = (heading * scale).unbind(-1)  # [B] each
    # p @ R with R = [[c, -s], [s, c]]: x' = c x + s y, y' = c y - s x, one matmul over the
    # points as rows (ONNX Runtime takes a trailing axis of 2 apart one element at a time)
    rot = torch.stack([torch.stack([c, -s], dim=-1), torch.stack([s, c], dim=-1)], dim=-2)  # [B, 2, 2]
    return torch.matmul(p.reshape(B, math.prod(p.shape[1:-1]), 2), rot).view(p.shape)
