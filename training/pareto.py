"""Pareto helpers (pure numpy, maximisation). The archive itself is training.racing."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Points = NDArray[np.float64]


def non_dominated(points: Points) -> NDArray[np.bool_]:
    """Mask of the points that no other point dominates (duplicates all kept)."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        ge = np.all(p >= p[i], axis=1)
        gt = np.any(p > p[i], axis=1)
        if np.any(ge & gt):
            keep[i] = False
    return keep
