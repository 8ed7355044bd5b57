"""Initial EqMotion features: filling missing steps, velocities, speeds, turning angles,
constant-velocity extrapolation and orthonormal DCT matrices.

Tracks are xy-major, ``[2, B, A, T]`` (see ``layers.py``). Everything here is either
linear in positions with coefficients that depend only on the validity masks (fill,
velocities, CV extrapolation, DCT) -- hence exactly SE(2) equivariant -- or a rotation
invariant (speeds, turning angles). Garbage in invalid entries never reaches an output:
only valid entries are ever gathered, and agents without any valid step are replaced
with ``torch.where`` (NaN-safe, unlike multiplying by a 0/1 mask).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


def dct_matrix(n: int, dtype: torch.dtype = torch.float32, device: torch.device | None = None) -> Tensor:
    """Orthonormal DCT-II matrix ``D`` [n, n] (row k = frequency k): ``D @ D.T = I``, so the
    inverse transform is ``D.T``. Over a time axis stored last: ``coef = x @ D.T``."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    t = torch.arange(n, dtype=torch.float64)[None, :]
    d = torch.cos(math.pi * (t + 0.5) * k / n) * math.sqrt(2.0 / n)
    d[0] = math.sqrt(1.0 / n)
    return d.to(dtype=dtype, device=device)


@dataclass
class Tracks:
    """Filled tracks and the step indices the model needs (all from the masks)."""

    x: Tensor  # [2, B, A, T] filled positions
    any_valid: Tensor  # [B, A] bool
    last: Tensor  # [B, A] long, last valid step (0 for an agent without valid steps)
    prev: Tensor  # [B, A, T] long, last valid step <= t (-1 if none)
    first: Tensor  # [B, A] long, first valid step (clamped to T - 1)

    def reference_step(self, window: int) -> Tensor:
        """Latest valid step ``<= last - window``, else the first valid step. [B, A] long."""
        j = (self.last - window).clamp(min=0)
        pj = self.prev.gather(-1, j.unsqueeze(-1))[..., 0]
        ok = (self.last >= window) & (pj >= 0)
        return torch.where(ok, pj, self.first)

    def at(self, steps: Tensor) -> Tensor:
        """Positions at per-track steps: steps [B, A] or [B, A, n] long -> [2, B, A(, n)]."""
        idx = steps if steps.dim() == 3 else steps.unsqueeze(-1)
        out = self.x.gather(-1, idx.unsqueeze(0).expand(2, -1, -1, -1))
        return out if steps.dim() == 3 else out[..., 0]

    def displacement(self, window: int) -> tuple[Tensor, Tensor, Tensor]:
        """Recent displacement x[last] - x[ref] over about ``window`` steps.
        Returns (displacement [2, B, A], last-position [2, B, A], step gap [B, A] long)."""
        ref = self.reference_step(window)
        ends = self.at(torch.stack([self.last, ref], dim=-1))  # [2, B, A, 2]
        xl, xr = ends.unbind(-1)
        return xl - xr, xl, self.last - ref


def fill_tracks(x: Tensor, mask: Tensor) -> Tracks:
    """Fill invalid steps equivariantly.

    x: [2, B, A, T] (invalid entries may hold anything, even NaN); mask: [B, A, T] bool.
    Interior gaps: linear interpolation between the neighbouring valid steps; before the
    first / after the last valid step: that valid position; an agent with no valid step:
    the origin (the focal agent's last position in model coordinates).
    """
    T = x.shape[-1]
    idx = torch.arange(T, device=x.device)
    # running max / min over a [T, T] triangle (not cummax / cummin: ONNX has neither)
    upto = idx[:, None] >= idx[None, :]  # [T (t), T (s)] s <= t
    prev = torch.where(upto, torch.where(mask, idx, -1).unsqueeze(-2), -1).amax(-1)  # [B, A, T] last valid <= t
    nxt = torch.where(upto.t(), torch.where(mask, idx, T).unsqueeze(-2), T).amin(-1)  # first valid >= t (T: none)
    p = torch.where(prev >= 0, prev, nxt).clamp_(max=T - 1)
    n = torch.where(nxt < T, nxt, p).clamp_(max=T - 1)
    alpha = (idx - p).to(x.dtype).div_((n - p).clamp(min=1).to(x.dtype))  # 0 when p == n
    ends = x.gather(-1, torch.cat([p, n], dim=-1).unsqueeze(0).expand(2, -1, -1, -1))  # [2, B, A, 2T]
    xp, xn = ends.split(T, dim=-1)
    any_valid = mask.any(-1)  # [B, A]
    filled = torch.where(any_valid.unsqueeze(-1), torch.lerp(xp, xn, alpha), 0.0)
    return Tracks(x=filled, any_valid=any_valid, last=prev[..., -1].clamp(min=0), prev=prev,
                  first=nxt[..., 0].clamp(max=T - 1))


def velocities(x: Tensor) -> Tensor:
    """V_t = X_t - X_{t-1}, V_0 := V_1, over the last (time) axis."""
    v = x[..., 1:] - x[..., :-1]
    return torch.cat([v[..., :1], v], dim=-1)


def speeds(v: Tensor, eps: float) -> Tensor:
    """|v| for xy-major v [2, ...] -> [...] (clamped square, finite gradient)."""
    return (v * v).sum(0).clamp_min(eps).sqrt()


def turning_angles(v: Tensor, speed: Tensor, stationary_speed: float, eps_cos: float,
                   cos_clamp: float) -> Tensor:
    """Unsigned angle between consecutive velocities (EqMotion), rotation invariant.

    v: [2, ..., T]; speed: [..., T] (= |v|). The cosine uses ``|a||b| + eps``, is clamped
    to ``[-cos_clamp, cos_clamp]`` (finite acos gradient), and the angle is defined as 0
    where either speed is below ``stationary_speed`` (jitter of a parked car would
    otherwise give random angles). Step 0 (previous velocity := V_0) has angle 0.
    Returns [..., T].
    """
    cos = (v[..., 1:] * v[..., :-1]).sum(0) / (speed[..., 1:] * speed[..., :-1] + eps_cos)
    angle = torch.acos(cos.clamp(-cos_clamp, cos_clamp))
    moving = torch.minimum(speed[..., 1:], speed[..., :-1]) >= stationary_speed
    angle = torch.where(moving, angle, 0.0)
    return torch.cat([torch.zeros_like(angle[..., :1]), angle], dim=-1)


def constant_velocity(tracks: Tracks, t_out: int, window: int) -> Tensor:
    """Constant-velocity extrapolation from the last valid step (linear in positions).

    Velocity = displacement between the last valid step and the reference step
    (:meth:`Tracks.reference_step`) divided by their step gap; 0 for a single valid step.
    A track whose last valid step is before T - 1 is extrapolated from there.
    Returns [2, B, A, t_out] (future steps T .. T + t_out - 1).
    """
    T = tracks.x.shape[-1]
    disp, xl, gap = tracks.displacement(window)  # [2, B, A], [2, B, A], [B, A]
    vel = disp / gap.clamp(min=1).to(disp.dtype)  # per step
    steps = torch.arange(1, t_out + 1, device=disp.device, dtype=disp.dtype)
    ahead = (T - 1 - tracks.last).to(disp.dtype).unsqueeze(-1) + steps  # [B, A, t_out]
    return torch.addcmul(xl.unsqueeze(-1), ahead, vel.unsqueeze(-1))
