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
    if "train_loss" not in rows[0]:
        raise ValueError(f"{log_csv}: no train_loss column (not a log.csv of eqdrive-train?)")
    # a run without validation (--val-fraction 0) has the loss panel only
    panels = [(k, label) for k, label in PANELS if k in rows[0]]
    epochs = [int(r["epoch"]) for r in rows]
    best = None
    if "val_minFDE" in rows[0]:
        fde = [float(r["val_minFDE"]) for r in rows]
        best = epochs[fde.index(min(fde))]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (key, label) in zip(axes[0], panels):
        ax.plot(epochs, [float(r[key]) for r in rows], color="tab:blue")
        if best is not None:
            ax.axvline(best, color="tab:red", ls="--", lw=0.8, label=f"best epoch {best}")
        ax.set_xlabel("epoch")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    if best is not None:
        axes[0][-1].legend()
    else:
        axes[0][0].set_title("train loss (no validation: every scene trains)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
