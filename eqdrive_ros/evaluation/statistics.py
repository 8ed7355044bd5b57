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


def mean_se(values: np.ndarray) -> MeanSE:
    """Mean and its standard error of ``values`` [N] (NaN SE below 2 values)."""
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    n = len(x)
    if n == 0:
        return MeanSE(float("nan"), float("nan"), 0)
    se = float(x.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return MeanSE(float(x.mean()), se, n)


def paired_difference(a: np.ndarray, b: np.ndarray) -> PairedDiff:
    """Paired comparison of per-scene values ``a`` and ``b`` (both [N], same scenes)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired values need the same scenes: {a.shape} vs {b.shape}")
    diff = mean_se(a - b)
    n = len(a)
    mb = float(b.mean()) if n else float("nan")
    if n < 2 or mb == 0.0:
        return PairedDiff(diff, float("nan") if mb == 0.0 or n == 0 else float(a.mean()) / mb - 1.0, float("nan"))
    ma = float(a.mean())
    ratio = ma / mb
    cov = np.cov(a, b, ddof=1) / n  # covariance of the two means
    var = (cov[0, 0] - 2.0 * ratio * cov[0, 1] + ratio * ratio * cov[1, 1]) / (mb * mb)
    return PairedDiff(diff, ratio - 1.0, float(np.sqrt(max(var, 0.0))))
