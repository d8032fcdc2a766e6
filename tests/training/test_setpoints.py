"""The first stage's prediction model on functions whose answers are known."""

from __future__ import annotations

import numpy as np

from training.setpoints import (
    GaussianProcess,
    Pool,
    ScoreModel,
    best_for,
    best_in_cell,
    candidate_pool,
    latin_hypercube,
    propose,
)


def _truth(x: np.ndarray) -> np.ndarray:
    """Two competing objectives over [-1, 1]^2: one peaks at (0.5, 0.5), the other at (-0.5, -0.5)."""
    a = 1.0 - 0.5 * np.sum((x - 0.5) ** 2, axis=1)
    b = 1.0 - 0.5 * np.sum((x + 0.5) ** 2, axis=1)
    return np.stack([a, b], axis=1)


def test_gp_interpolates_a_smooth_function() -> None:
    rng = np.random.default_rng(0)
    x = latin_hypercube(rng, 30, 2)
    y = _truth(x)[:, 0]
    gp = GaussianProcess().fit(x, y)
    xt = rng.uniform(-1, 1, (200, 2))
    mu, sd = gp.predict(xt)
    assert np.sqrt(np.mean((mu - _truth(xt)[:, 0]) ** 2)) < 0.1 * y.std()
    # Far less sure far from the data than at it.
    _, sd_at = gp.predict(x[:5])
    assert sd_at.max() < sd.mean()


def test_latin_hypercube_fills_every_stratum() -> None:
    x = latin_hypercube(np.random.default_rng(1), 10, 3)
    assert x.min() >= -1 and x.max() <= 1
    for j in range(3):
        assert sorted(((x[:, j] + 1) / 2 * 10).astype(int).tolist()) == list(range(10))


def test_best_set_point_follows_the_preference() -> None:
    rng = np.random.default_rng(2)
    x = latin_hypercube(rng, 40, 2)
    model = ScoreModel(x, _truth(x))
    pool = candidate_pool(model, rng, n_random=3000, n_local=5)
    best = pool.x[best_for(pool, np.array([[1.0, 0.0], [0.0, 1.0]]), kappa=-1.0)]
    np.testing.assert_allclose(best[0], [0.5, 0.5], atol=0.15)
    np.testing.assert_allclose(best[1], [-0.5, -0.5], atol=0.15)


def test_proposals_are_distinct() -> None:
    rng = np.random.default_rng(3)
    x = latin_hypercube(rng, 12, 2)
    pool = candidate_pool(ScoreModel(x, _truth(x)), rng, n_random=500, n_local=5)
    props = propose(pool, np.array([[1.0, 0.0]] * 4), kappa=1.0, min_dist=0.1)
    assert len(props) == 4
    d = np.linalg.norm(props[:, None] - props[None], axis=-1)
    assert d[np.triu_indices(4, 1)].min() >= 0.1


def test_best_in_cell_keeps_only_points_no_worse_than_the_floor_across_the_cell() -> None:
    # Three set points: the floor, one that buys objective 5 with objective 2, one that gains a little on 5.
    mean = np.array([[0.5] * 6, [0.5, 0.5, 0.1, 0.5, 0.5, 0.6], [0.5] * 5 + [0.55]])
    pool = Pool(np.zeros((3, 2)), mean, np.zeros((3, 6)))
    centre = np.array([0.05] * 5 + [0.75])
    edge = np.array([0.04, 0.09, 0.19, 0.01, 0.02, 0.65])
    assert best_for(pool, centre[None], 0.0)[0] == 1  # the centre alone prefers the trade
    assert best_in_cell(pool, centre, np.vstack([centre, edge]), mean[0], 0.0) == 2
    # A floor nothing reaches everywhere: none.
    assert best_in_cell(pool, centre, np.vstack([centre, edge]), np.full(6, 0.9), 0.0) is None
