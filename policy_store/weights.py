"""Preference weight vectors: the checks shared by manifest entries and requests.

A manifest entry's weights must already be a point of the simplex (the trainer
conditioned the policy on exactly that vector). A *requested* vector only has to
be a usable direction: positive parts are normalised to sum 1, so a caller may
pass raw scores such as (2, 1, 1, 1, 1, 1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from policy_store.errors import InvalidWeightsError

N_OBJECTIVES = 6
SUM_TOLERANCE = 1e-6

WeightsLike = Sequence[float] | NDArray[np.floating[Any]]


def weights_problem(values: Sequence[float], n: int = N_OBJECTIVES, *, require_sum_one: bool) -> str | None:
    """The first reason `values` is unusable as a weight vector, or None."""
    if len(values) != n:
        return f"expected {n} weights, got {len(values)}"
    bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
    if bad:
        return f"non-finite weight at index {bad}: {[values[i] for i in bad]}"
    neg = [i for i, v in enumerate(values) if v < 0]
    if neg:
        return f"negative weight at index {neg}: {[values[i] for i in neg]}"
    total = sum(values)
    if not math.isfinite(total):
        return "weights are too large to normalise"
    if total <= 0:
        return "all weights are zero"
    if require_sum_one and abs(total - 1.0) > SUM_TOLERANCE:
        return f"weights sum to {total:.9g}, not 1 (tolerance {SUM_TOLERANCE:g})"
    return None


def request_vector(weights: WeightsLike, n: int = N_OBJECTIVES) -> NDArray[np.float64]:
    """Check a requested weight vector; return [w_1 .. w_n, sum(w)] without dividing.

    Selection is invariant to scaling w (the sum is carried along), so the hot
    path skips the division. Plain Python on six floats beats numpy here (one
    numpy reduction costs ~2 µs on the edge CPU); the detailed checks only run
    on failure, to build the message.
    """
    try:
        if isinstance(weights, np.ndarray):
            vals = weights.tolist() if weights.shape == (n,) else None
        else:
            vals = [float(x) for x in weights]
    except (TypeError, ValueError) as exc:
        raise InvalidWeightsError(f"requested weights refused: not a numeric vector ({exc})") from None
    if vals is None:
        raise InvalidWeightsError(f"requested weights refused: expected shape ({n},), got {np.shape(weights)}")
    if len(vals) == n:
        total = sum(vals)
        if 0.0 < total < math.inf and min(vals) >= 0.0:
            vals.append(total)
            return np.array(vals, dtype=np.float64)
    reason = weights_problem([float(v) for v in vals], n, require_sum_one=False)
    raise InvalidWeightsError(f"requested weights refused: {reason or 'unusable vector'}")


def normalise_request(weights: WeightsLike, n: int = N_OBJECTIVES) -> NDArray[np.float64]:
    """A requested weight vector, checked and scaled to sum 1."""
    v = request_vector(weights, n)
    return v[:n] / v[n]
