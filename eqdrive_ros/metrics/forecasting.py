"""Multi-modal forecasting metrics with the argoverse-api conventions (K modes).

For each sample, the mode with the smallest final displacement (minFDE) is "the" mode:
minADE is that mode's average displacement, MR counts minFDE > 2 m, and brier-minFDE adds
(1 − p)² with p that mode's probability. The paper-style minADE takes the minimum ADE
over modes independently (``minADE_indep``). Short horizons (1 s, 2 s) repeat the same
rules on the first 10 / 20 steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MetricConfig:
    miss_threshold_m: float = 2.0
    step_hz: float = 10.0
    short_horizons_s: tuple[float, ...] = (1.0, 2.0)


def _at_horizon(pred: np.ndarray, probs: np.ndarray, gt: np.ndarray, steps: int) -> dict[str, np.ndarray]:
    err = pred[:, :, :steps] - gt[:, None, :steps]  # [N, H, T, 2]
    dist = np.sqrt((err * err).sum(-1))  # [N, H, T]
    ade = dist.mean(-1)  # [N, H]
    fde = dist[:, :, -1]  # [N, H]
    best = fde.argmin(axis=1)  # [N]
    rows = np.arange(len(best))
    return {
        "minFDE": fde[rows, best],
        "minADE": ade[rows, best],
        "minADE_indep": ade.min(axis=1),
        "p_best": probs[rows, best],
    }


def forecast_errors(
    pred: np.ndarray, probs: np.ndarray, gt: np.ndarray, cfg: MetricConfig | None = None
) -> dict[str, np.ndarray]:
    """Per-sample errors.

    pred: [N, H, T, 2] metres; probs: [N, H] (rows sum to 1); gt: [N, T, 2].
    Returns arrays of shape [N]: minADE, minFDE, MR (0/1), brier_minFDE, minADE_indep,
    and minADE_<s>s / minFDE_<s>s for the short horizons.
    """
    cfg = cfg or MetricConfig()
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    if pred.ndim != 4 or gt.shape != (pred.shape[0], pred.shape[2], 2) or probs.shape != pred.shape[:2]:
        raise ValueError(f"shape mismatch: pred {pred.shape}, probs {probs.shape}, gt {gt.shape}")
    full = _at_horizon(pred, probs, gt, pred.shape[2])
    out = {
        "minADE": full["minADE"],
        "minFDE": full["minFDE"],
        "MR": (full["minFDE"] > cfg.miss_threshold_m).astype(np.float64),
        "brier_minFDE": full["minFDE"] + (1.0 - full["p_best"]) ** 2,
        "minADE_indep": full["minADE_indep"],
    }
    for seconds in cfg.short_horizons_s:
        steps = int(round(seconds * cfg.step_hz))
        if steps < pred.shape[2]:
            short = _at_horizon(pred, probs, gt, steps)
            out[f"minADE_{seconds:g}s"] = short["minADE"]
            out[f"minFDE_{seconds:g}s"] = short["minFDE"]
    return out


def summarize(errors: dict[str, np.ndarray]) -> dict[str, float]:
    """Means over samples (MR becomes a rate)."""
    return {k: float(np.mean(v)) if len(v) else float("nan") for k, v in errors.items()}
