"""Selection: the fast Selector agrees with the brute-force definition, ties are deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policy_store import InvalidWeightsError, Layouts, PolicyStore, Selector
from policy_store.selection import reference_select
from policy_store.weights import normalise_request

from .conftest import ArchiveFactory


def _random_front(n: int, seed: int) -> tuple[list[str], np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ids = [f"e{k:03d}" for k in rng.permutation(n)]  # ids not in row order: the tie-break must use ids
    weights = rng.dirichlet(np.ones(6), n)
    means = rng.normal(0.5, 0.2, (n, 6))
    return ids, weights, means


@pytest.mark.parametrize("mode", ["nearest", "utility"])
@pytest.mark.parametrize("lam", [None, [4.0, 1.0, 1.0, 0.5, 1.0, 2.0]])
def test_matches_brute_force_on_random_requests(mode: str, lam: list[float] | None) -> None:
    ids, weights, means = _random_front(100, seed=3)
    sel = Selector(ids, weights, means, lam)
    rng = np.random.default_rng(4)
    requests = list(rng.dirichlet(np.ones(6), 500))
    requests += list(rng.uniform(0.0, 5.0, (100, 6)))  # unnormalised: normalised first
    requests += [np.eye(6)[j] for j in range(6)] + [weights[k] for k in range(0, 100, 10)]  # corners, exact hits
    for w in requests:
        assert sel.select(w, mode) == reference_select(ids, weights, means, w, mode, lam)  # type: ignore[arg-type]


def test_nearest_is_the_weighted_euclidean_rule() -> None:
    ids = ["a", "b"]
    weights = np.array([[0.5, 0.5, 0, 0, 0, 0], [0.2, 0.3, 0.5, 0, 0, 0]], dtype=float)
    means = np.zeros((2, 6))
    w = [0.5, 0.3, 0.2, 0, 0, 0]
    # d_a^2 = 0.04 l2 + 0.04 l3, d_b^2 = 0.09 l1 + 0.09 l3
    assert Selector(ids, weights, means).select(w) == 0  # 0.08 < 0.18
    # Weighting cycle_time 5x: a's cycle_time mismatch now costs more than b's: 0.24 > 0.18.
    assert Selector(ids, weights, means, [1, 5, 1, 1, 1, 1]).select(w) == 1


def test_ties_nearest_then_utility_then_id() -> None:
    # Three entries with identical weights: nearest ties on distance; c and a tie on utility too.
    ids = ["c", "b", "a", "far"]
    w_row = [0.5, 0.5, 0, 0, 0, 0]
    weights = np.array([w_row, w_row, w_row, [0, 0, 0, 0, 0, 1]], dtype=float)
    means = np.array([[1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0], [9, 9, 9, 9, 9, 9]], dtype=float)
    sel = Selector(ids, weights, means)
    for _ in range(3):
        assert ids[sel.select(w_row, "nearest")] == "a"  # utility tie between a and c -> id 'a'
        assert ids[sel.select([1, 0, 0, 0, 0, 0], "nearest")] == "a"
    assert ids[sel.select(w_row, "utility")] == "far"
    # Utility ties: 'far' out of the way, then smallest distance, then id.
    means2 = np.array([[1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]], dtype=float)
    sel2 = Selector(ids, weights, means2)
    assert ids[sel2.select([1, 0, 0, 0, 0, 0], "utility")] == "a"  # a, b, c equidistant: id order
    assert ids[sel2.select([0, 0, 0, 0, 0, 1], "utility")] == "far"  # all tie on utility 0: 'far' is nearest
    for w in ([1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 1], w_row):
        for mode in ("nearest", "utility"):
            assert sel2.select(w, mode) == reference_select(ids, weights, means2, w, mode)


def test_equidistant_distinct_rows_tie_on_utility() -> None:
    ids = ["x", "y"]
    weights = np.array([[0.6, 0.4, 0, 0, 0, 0], [0.4, 0.6, 0, 0, 0, 0]], dtype=float)
    means = np.array([[0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0]], dtype=float)
    assert Selector(ids, weights, means).select([0.5, 0.5, 0, 0, 0, 0]) == 1  # same distance, y has more utility


@pytest.mark.parametrize(
    ("weights", "reason"),
    [
        ([0.2] * 5, "expected 6 weights, got 5"),
        ([0.2, 0.2, 0.2, 0.2, 0.2, -0.1], "negative weight at index"),
        ([0.2, math.nan, 0.2, 0.2, 0.2, 0.2], "non-finite"),
        ([0.2, math.inf, 0.2, 0.2, 0.2, 0.2], "non-finite"),
        ([0.0] * 6, "all weights are zero"),
        (np.ones((2, 6)), r"expected shape \(6,\)"),
        (["a"] * 6, "not a numeric vector"),
        ([1e308] * 6, "weights are too large"),
    ],
)
def test_requested_weights_refused(weights: object, reason: str) -> None:
    with pytest.raises(InvalidWeightsError, match=f"requested weights refused: {reason}"):
        normalise_request(weights)  # type: ignore[arg-type]


def test_positive_requests_are_normalised(store: PolicyStore) -> None:
    sel = store.select([2, 2, 2, 2, 2, 2])
    np.testing.assert_allclose(sel.weights, np.full(6, 1 / 6))
    assert store.select(np.array([2, 1, 1, 1, 1, 1])).id == store.select([0.4, 0.2, 0.2, 0.2, 0.2, 0.2]).id
    with pytest.raises(InvalidWeightsError):
        store.select([0, 0, 0, 0, 0, 0])


def test_store_select_matches_brute_force(layouts: Layouts, make_archive: ArchiveFactory) -> None:
    s = PolicyStore(layouts, distance_weights=[1, 1, 2, 1, 1, 1])
    a = s.load(make_archive(n_entries=30, share_files=3))
    rng = np.random.default_rng(7)
    for w in rng.dirichlet(np.ones(6), 300):
        for mode in ("nearest", "utility"):
            got = s.select(w, mode)
            want = reference_select(a.ids, a.weight_matrix, a.objective_matrix, w, mode, [1, 1, 2, 1, 1, 1])
            assert got.entry is a.entries[want] and got.mode == mode and got.archive is a


def test_bad_selector_inputs() -> None:
    ids, weights, means = _random_front(3, 0)
    with pytest.raises(InvalidWeightsError, match="distance weights"):
        Selector(ids, weights, means, [1, 1, 1, 1, 1, -1])
    with pytest.raises(ValueError, match="unknown selection mode"):
        Selector(ids, weights, means).select([1] * 6, "random")  # type: ignore[arg-type]
