"""The paired test behind every win, tie or loss against a baseline (`compare`, `assess`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import stats

ALPHA = 0.05


def _p_value(d: NDArray[np.float64]) -> float:
    if np.ptp(d) < 1e-12:
        # No spread (the same policy, or a constant offset): the t statistic is undefined.
        return 0.0 if abs(float(d[0])) > 1e-12 else 1.0
    return float(stats.ttest_1samp(d, 0.0).pvalue)


def paired_verdict(d: NDArray[np.float64], alpha: float = ALPHA) -> tuple[float, str]:
    """(p, verdict) of a two-sided paired t-test on per-seed differences `d`: win, tie or loss."""
    pval, mean = _p_value(d), float(d.mean())
    verdict = "win" if pval < alpha and mean > 0 else "loss" if pval < alpha and mean < 0 else "tie"
    return pval, verdict
