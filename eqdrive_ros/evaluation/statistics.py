"""Means with standard errors, and paired comparisons of two methods on the same scenes.

A comparison of two forecasters on the same scenes is a PAIRED comparison: most of the
scene-to-scene spread (hard junctions, parked cars) is shared, so the standard error of
the per-scene difference is far smaller than either method's own. Relative differences
(``mean(a) / mean(b) - 1``, the "12 % below" of a target) get their SE by the delta
method from the same per-scene pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MeanSE:
    mean: float
    se: float  # standard error of the mean (sample std / sqrt(n))
    n: int

    def fmt(self, digits: int = 3) -> str:
        return f"{self.mean:.{digits}f} ± {self.se:.{digits}f}"


@dataclass(frozen=True)
class PairedDiff:
    """``a`` against ``b`` on the same n scenes."""

    diff: MeanSE  # mean of a - b
    relative: float  # mean(a) / mean(b) - 1
    relative_se: float  # delta-method SE of ``relative``

    def fmt(self, digits: int = 3) -> str:
        return (f"{self.diff.mean:+.{digits}f} ± {self.diff.se:.{digits}f} "
                f"({100 * self.relative:+.1f} ± {100 * self.relative_se:.1f} %)")


def _var_of_mean(residuals: np.ndarray, clusters: np.ndarray | None) -> float:
    """Variance of a mean from its rows' residuals: rows independent (sample variance / n),
    or rows of one cluster (e.g. several tracks of one scene) correlated: the
    cluster-robust G/(G-1) sum_g (sum of the cluster's residuals)^2 / n^2."""
    n = len(residuals)
    if clusters is None:
        return float((residuals ** 2).sum() / (n - 1) / n)
    _, group = np.unique(np.asarray(clusters), return_inverse=True)
    sums = np.bincount(group.reshape(-1), weights=residuals)
    g = len(sums)
    if g < 2:
        return float("nan")
    return float(g / (g - 1) * (sums ** 2).sum() / (n * n))


def mean_se(values: np.ndarray, clusters: np.ndarray | None = None) -> MeanSE:
    """Mean and its standard error of ``values`` [N] (NaN SE below 2 values);
    ``clusters`` [N] (optional) names the rows that are not independent of each other."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    n = len(x)
    if n == 0:
        return MeanSE(float("nan"), float("nan"), 0)
    se = float(np.sqrt(_var_of_mean(x - x.mean(), clusters))) if n > 1 else float("nan")
    return MeanSE(float(x.mean()), se, n)


def paired_difference(a: np.ndarray, b: np.ndarray, clusters: np.ndarray | None = None) -> PairedDiff:
    """Paired comparison of per-scene values ``a`` and ``b`` (both [N], same scenes;
    ``clusters`` as for :func:`mean_se`)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired values need the same scenes: {a.shape} vs {b.shape}")
    diff = mean_se(a - b, clusters)
    n = len(a)
    mb = float(b.mean()) if n else float("nan")
    if n < 2 or mb == 0.0:
        return PairedDiff(diff, float("nan") if mb == 0.0 or n == 0 else float(a.mean()) / mb - 1.0, float("nan"))
    ma = float(a.mean())
    ratio = ma / mb
    # delta method: the ratio's influence of each row, (a - ma - ratio (b - mb)) / mb
    influence = (a - ma - ratio * (b - mb)) / mb
    var = _var_of_mean(influence, clusters)
    return PairedDiff(diff, ratio - 1.0, float(np.sqrt(max(var, 0.0))))


def training_spread(means: np.ndarray | list[float]) -> float:
    """The sample standard deviation of one recipe's aggregate over its trainings
    (each training's mean over the same scenes); NaN below two trainings."""
    x = np.asarray(means, dtype=np.float64).reshape(-1)
    return float(x.std(ddof=1)) if len(x) > 1 else float("nan")


def training_var_of_mean(means: np.ndarray | list[float] | tuple[float, ...]) -> float:
    """The variance of the mean over a side's trainings, spread² / trainings; 0 for one
    training (its noise is unknown and left out)."""
    n = len(means)
    return training_spread(means) ** 2 / n if n > 1 else 0.0


def with_training_noise(paired: PairedDiff, mean_a: float, mean_b: float, var_a: float, var_b: float) -> PairedDiff:
    """``paired`` (its SE over scenes: the models held fixed) widened by each side's
    training noise. ``var_a``, ``var_b``: the variance of each side's mean over its
    trainings, spread² / trainings (0 for a side trained once, whose noise is unknown).
    A recipe's trainings shift every scene of a run together, which the scenes' SE does
    not see; the sum of the two variances is the SE of "recipe A against recipe B"."""
    se = float(np.sqrt(paired.diff.se ** 2 + var_a + var_b))
    if not mean_b:
        return PairedDiff(MeanSE(paired.diff.mean, se, paired.diff.n), paired.relative, float("nan"))
    ratio = mean_a / mean_b
    rel_var = paired.relative_se ** 2 + (var_a + ratio ** 2 * var_b) / mean_b ** 2  # delta method for Ma / Mb
    return PairedDiff(MeanSE(paired.diff.mean, se, paired.diff.n), paired.relative, float(np.sqrt(rel_var)))
