"""Paper-style figure of one forecast: lanes, histories, ground truth, 6 shaded modes.

Everything is drawn in the focal agent's centred frame (metres, origin = its position at
the prediction time) so the figure is readable whatever the city coordinates are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LANE_COLOR = "#b8b8b8"
NEIGHBOUR_COLOR = "#6a6a6a"
HISTORY_COLOR = "#1f5fbf"
TRUTH_COLOR = "#d62728"
PRED_COLOR = "#ff8c00"
MIN_ALPHA = 0.15
VIEW_MARGIN_M = 10.0


@dataclass
class ForecastFigure:
    """What one panel shows (all [.., 2] arrays centred on the focal agent)."""

    title: str
    lanes: Sequence[np.ndarray]  # each [K, 2]
    neighbours: Sequence[np.ndarray]  # each [t, 2] observed history (valid steps only)
    history: np.ndarray  # [t, 2] focal history (valid steps only)
    prediction: np.ndarray  # [H, T_out, 2]
    probs: np.ndarray  # [H]
    truth: np.ndarray | None = None  # [T_out, 2]


def draw(ax: plt.Axes, fig: ForecastFigure) -> None:
    for lane in fig.lanes:
        ax.plot(lane[:, 0], lane[:, 1], color=LANE_COLOR, lw=1.0, zorder=1)
        if len(lane) >= 2:  # direction of travel
            mid = len(lane) // 2
            d = lane[min(mid + 1, len(lane) - 1)] - lane[mid]
            ax.annotate("", xy=lane[mid] + d, xytext=lane[mid],
                        arrowprops={"arrowstyle": "->", "color": LANE_COLOR, "lw": 0.8}, zorder=1)
    for track in fig.neighbours:
        if len(track):
            ax.plot(track[:, 0], track[:, 1], color=NEIGHBOUR_COLOR, lw=1.5, zorder=2)
            ax.scatter(track[-1:, 0], track[-1:, 1], color=NEIGHBOUR_COLOR, s=12, zorder=2)
    ax.plot(fig.history[:, 0], fig.history[:, 1], color=HISTORY_COLOR, lw=2.5, zorder=4, label="history")
    ax.scatter([fig.history[-1, 0]], [fig.history[-1, 1]], color=HISTORY_COLOR, s=30, zorder=5)
    top = float(np.max(fig.probs)) if len(fig.probs) else 1.0
    order = np.argsort(fig.probs)  # most likely drawn last (on top)
    for rank, h in enumerate(order):
        alpha = MIN_ALPHA + (1.0 - MIN_ALPHA) * float(fig.probs[h]) / max(top, 1e-9)
        path = np.vstack([fig.history[-1:], fig.prediction[h]])
        ax.plot(path[:, 0], path[:, 1], color=PRED_COLOR, lw=2.0, alpha=alpha, zorder=6,
                label="prediction" if rank == len(order) - 1 else None)
        ax.annotate(f"{fig.probs[h]:.2f}", fig.prediction[h, -1], fontsize=7, alpha=max(alpha, 0.5),
                    color="#8a4b00", zorder=7)
    if fig.truth is not None:
        path = np.vstack([fig.history[-1:], fig.truth])
        ax.plot(path[:, 0], path[:, 1], color=TRUTH_COLOR, lw=2.0, ls="--", zorder=5, label="ground truth")
    pts = [fig.history, fig.prediction.reshape(-1, 2)] + ([fig.truth] if fig.truth is not None else [])
    allp = np.vstack(pts)
    lo, hi = allp.min(0) - VIEW_MARGIN_M, allp.max(0) + VIEW_MARGIN_M
    span = max(hi - lo) / 2
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_aspect("equal")
    ax.set_title(fig.title, fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    ax.grid(alpha=0.2)


def save_figures(figures: Sequence[ForecastFigure], path: Path, columns: int = 3) -> Path:
    """Draw panels in a grid and write a PNG."""
    n = len(figures)
    cols = min(columns, max(n, 1))
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 5 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, f in zip(axes.ravel(), figures):
        draw(ax, f)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
