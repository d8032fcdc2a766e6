"""The non-dominated filter on a hand-made front."""

from __future__ import annotations

import numpy as np

from training.pareto import non_dominated


def test_non_dominated_mask() -> None:
    pts = np.array([[1, 0], [0, 1], [0.5, 0.5], [0.4, 0.4], [0.5, 0.5]], dtype=float)
    assert non_dominated(pts).tolist() == [True, True, True, False, True]
