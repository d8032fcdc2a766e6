"""How much of each objective the seed decides: a two-way split of the sum of squares.

Scores of P policies on the same S seeds form a P x S table per objective. With
one episode per cell, the classical two-way analysis without replication splits
the total sum of squares about the grand mean into a policy part (row means), a
seed part (column means) and the residual (policy x seed interaction plus
noise). An objective that measures the controller has most of its variance in
the policy part; one that measures the episode's luck has it in the seed part.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray


class Split(NamedTuple):
    """Shares of the total sum of squares (they add up to 1) and the total itself."""

    policy: float
    seed: float
    residual: float
    total_ss: float


def two_way_split(table: NDArray[np.float64]) -> Split:
    """Policy / seed / residual shares of the sum of squares of a (policies, seeds) table."""
    x = np.asarray(table, dtype=np.float64)
    if x.ndim != 2 or min(x.shape) < 2:
        raise ValueError(f"need a (policies, seeds) table with at least 2 of each, got shape {x.shape}")
    grand = x.mean()
    total = float(((x - grand) ** 2).sum())
    if total == 0.0:
        return Split(0.0, 0.0, 0.0, 0.0)
    ss_policy = float(x.shape[1] * ((x.mean(axis=1) - grand) ** 2).sum())
    ss_seed = float(x.shape[0] * ((x.mean(axis=0) - grand) ** 2).sum())
    ss_res = max(0.0, total - ss_policy - ss_seed)
    return Split(ss_policy / total, ss_seed / total, ss_res / total, total)


def ceiling_share(scores: NDArray[np.float64], ceiling: float = 1.0, tol: float = 1e-9) -> float:
    """Fraction of episodes whose score sits at the ceiling."""
    s = np.asarray(scores, dtype=np.float64)
    return float(np.mean(s >= ceiling - tol)) if s.size else 0.0
