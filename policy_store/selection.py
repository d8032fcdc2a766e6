"""Choosing an entry of the Pareto front for the current preference weights.

Nearest mode (the article's rule): the entry whose conditioning weights are
closest to the requested ones,

    d(w, w_i) = sqrt( sum_j lambda_j (w_j - w_ij)^2 ),

lambda = ones by default (every objective's weight counts the same). Utility
mode: the entry maximising the predicted utility w · mean_i of its evaluated
objectives. Ties are broken deterministically: nearest mode by smallest
distance, then highest utility, then entry id (lexicographic); utility mode by
highest utility, then smallest distance, then id. Two scores (squared distances
or utilities) within TIE_TOLERANCE of each other count as a tie.

The matrices are precomputed, rows sorted by id, so the last tie-break is
"lowest row" and a call is one mat-vec, an argmin and a tie count.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from policy_store.errors import InvalidWeightsError
from policy_store.weights import N_OBJECTIVES, WeightsLike, normalise_request, request_vector, weights_problem

Mode = Literal["nearest", "utility"]
MODES: tuple[Mode, ...] = ("nearest", "utility")
#: Two scores closer than this are a tie (scores are O(1); float64 rounding is ~1e-16).
TIE_TOLERANCE = 1e-12


def check_distance_weights(distance_weights: WeightsLike | None) -> NDArray[np.float64]:
    """lambda: six finite, non-negative values, not all zero (not normalised: only ratios matter)."""
    if distance_weights is None:
        return np.ones(N_OBJECTIVES)
    lam = np.asarray(distance_weights, dtype=np.float64).ravel()
    reason = weights_problem(lam.tolist(), require_sum_one=False)
    if reason is not None:
        raise InvalidWeightsError(f"distance weights (lambda) refused: {reason}")
    return lam


class Selector:
    """Nearest / best-utility lookup over one archive's entries.

    With s = lambda, d_i^2 - |w|_s^2 = sum_j s_j w_ij^2 - 2 sum_j s_j w_ij w_j: the
    request-independent part is a column of the precomputed matrix, so one
    mat-vec with [w, 1] gives every entry's score. The request is passed
    unnormalised as [w, sum(w)], which scales every score by sum(w) and changes no
    comparison.
    """

    def __init__(
        self,
        ids: Sequence[str],
        weights: NDArray[np.floating[Any]],
        means: NDArray[np.floating[Any]],
        distance_weights: WeightsLike | None = None,
    ) -> None:
        n = len(ids)
        if n < 1:
            raise ValueError("a selector needs at least one entry")
        w_mat = np.asarray(weights, dtype=np.float64).reshape(n, N_OBJECTIVES)
        m_mat = np.asarray(means, dtype=np.float64).reshape(n, N_OBJECTIVES)
        lam = check_distance_weights(distance_weights)
        lam.setflags(write=False)
        self.distance_weights = lam
        order = sorted(range(n), key=lambda i: ids[i])
        self._order = order  # sorted row -> original index (a list: fastest to index with a scalar)
        self._ids = [ids[i] for i in order]
        w_sorted = w_mat[order]
        sq = np.einsum("ij,ij->i", w_sorted * lam, w_sorted)
        # [-2 lambda*w_i | sum_j lambda_j w_ij^2] and [mean_i | 0], both dotted with [w, 1].
        self._dist = np.ascontiguousarray(np.hstack([-2.0 * w_sorted * lam, sq[:, None]]))
        self._util = np.ascontiguousarray(np.hstack([m_mat[order], np.zeros((n, 1))]))
        for m in (self._dist, self._util):
            m.setflags(write=False)

    def __len__(self) -> int:
        return len(self._ids)

    def _nearest_row(self, wa: NDArray[np.float64]) -> int:
        # wa = [w, sum(w)]: scores are scaled by sum(w), and so is the tie tolerance.
        score = np.dot(self._dist, wa)
        i = int(score.argmin())
        thr = float(score[i]) + TIE_TOLERANCE * float(wa[-1])
        if np.count_nonzero(score <= thr) > 1:
            ties = np.flatnonzero(score <= thr)
            u = np.dot(self._util[ties], wa)
            i = int(ties[int(np.flatnonzero(u >= u.max() - TIE_TOLERANCE * float(wa[-1]))[0])])
        return i

    def _utility_row(self, wa: NDArray[np.float64]) -> int:
        u = np.dot(self._util, wa)
        i = int(u.argmax())
        thr = float(u[i]) - TIE_TOLERANCE * float(wa[-1])
        if np.count_nonzero(u >= thr) > 1:
            ties = np.flatnonzero(u >= thr)
            score = np.dot(self._dist[ties], wa)
            i = int(ties[int(np.flatnonzero(score <= score.min() + TIE_TOLERANCE * float(wa[-1]))[0])])
        return i

    def choose(self, weights: WeightsLike, mode: Mode = "nearest") -> tuple[int, NDArray[np.float64]]:
        """(original index, [w, sum(w)]) for a request: the store's hot path."""
        wa = request_vector(weights)
        if mode == "nearest":
            row = self._nearest_row(wa)
        elif mode == "utility":
            row = self._utility_row(wa)
        else:
            raise ValueError(f"unknown selection mode {mode!r}; available: {', '.join(MODES)}")
        return self._order[row], wa

    def select(self, weights: WeightsLike, mode: Mode = "nearest") -> int:
        """Original index of the chosen entry (requested weights validated first)."""
        return self.choose(weights, mode)[0]

    def nearest(self, weights: WeightsLike) -> int:
        return self.choose(weights, "nearest")[0]

    def best_utility(self, weights: WeightsLike) -> int:
        return self.choose(weights, "utility")[0]


def reference_select(
    ids: Sequence[str],
    weights: NDArray[np.floating[Any]],
    means: NDArray[np.floating[Any]],
    request: WeightsLike,
    mode: Mode = "nearest",
    distance_weights: WeightsLike | None = None,
) -> int:
    """Brute force, written for clarity: the definition the fast Selector must match."""
    w = normalise_request(request)
    lam = check_distance_weights(distance_weights)
    d2 = [sum(lam[j] * (w[j] - float(weights[i][j])) ** 2 for j in range(N_OBJECTIVES)) for i in range(len(ids))]
    neg_u = [-sum(w[j] * float(means[i][j]) for j in range(N_OBJECTIVES)) for i in range(len(ids))]
    keys = (d2, neg_u) if mode == "nearest" else (neg_u, d2)  # both: smaller is better
    cands = list(range(len(ids)))
    for key in keys:
        best = min(key[i] for i in cands)
        cands = [i for i in cands if key[i] <= best + TIE_TOLERANCE]
    return min(cands, key=lambda i: ids[i])
