"""Training curves of a run (``log.csv`` written by the trainer) as one PNG."""

from __future__ import annotations

import csv
from pathlib import Path

PANELS = (("train_loss", "train loss"), ("val_minFDE", "val minFDE (m)"), ("val_MR", "val miss rate"))


def plot_training_log(log_csv: Path, out_png: Path, title: str = "") -> Path:
    """Loss and validation minFDE / MR per epoch, the best epoch marked. Raises
    ValueError for a log without rows or without the expected columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{log_csv}: no epochs logged")
    missing = [k for k, _ in PANELS if k not in rows[0]]
    if missing:
        raise ValueError(f"{log_csv}: missing columns {missing} (not a log.csv of eqdrive-train?)")
    epochs = [int(r["epoch"]) for r in rows]
    fde = [float(r["val_minFDE"]) for r in rows]
    best = epochs[fde.index(min(fde))]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.2))
    for ax, (key, label) in zip(axes, PANELS):
        ax.plot(epochs, [float(r[key]) for r in rows], color="tab:blue")
        ax.axvline(best, color="tab:red", ls="--", lw=0.8, label=f"best epoch {best}")
        ax.set_xlabel("epoch")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[1].legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
