"""Prioritised replay samples in proportion to priority^alpha and corrects with IS weights."""

from __future__ import annotations

import numpy as np

from training.replay import PrioritizedReplay, SumTree


def test_sum_tree_matches_cumulative_search() -> None:
    rng = np.random.default_rng(0)
    pr = rng.uniform(0.1, 2.0, 37)
    tree = SumTree(37)
    tree.update(np.arange(37), pr)
    assert tree.total == np.float64(pr.sum()).item() or abs(tree.total - pr.sum()) < 1e-9
    vals = rng.uniform(0, pr.sum(), 500)
    np.testing.assert_array_equal(tree.find(vals), np.searchsorted(np.cumsum(pr), vals))


def _buffer(n: int = 4) -> PrioritizedReplay:
    rb = PrioritizedReplay(16, obs_dim=3, act_dim=2, rew_dim=6, alpha=1.0, eps=0.0, seed=1)
    for i in range(n):
        rb.add(
            np.full(3, i, np.float32), np.zeros(2, np.float32), np.zeros(6, np.float32), np.zeros(3, np.float32), False
        )
    return rb


def test_sampling_follows_priorities() -> None:
    rb = _buffer()
    rb.update_priorities(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    counts = np.zeros(4)
    for _ in range(400):
        data, idx, _ = rb.sample(10, beta=0.4)
        np.add.at(counts, idx, 1)
        np.testing.assert_array_equal(data["obs"][:, 0], idx)
    freq = counts / counts.sum()
    np.testing.assert_allclose(freq, [0.1, 0.2, 0.3, 0.4], atol=0.03)


def test_importance_weights_favour_rare_samples() -> None:
    rb = _buffer()
    rb.update_priorities(np.arange(4), np.array([1.0, 1.0, 1.0, 9.0]))
    _, idx, w = rb.sample(64, beta=1.0)
    assert w.max() == 1.0
    assert np.all(w[idx == 3] < w[idx != 3].min())


def test_new_transitions_get_the_max_priority() -> None:
    rb = _buffer(2)
    rb.update_priorities(np.array([0]), np.array([5.0]))
    rb.add(np.zeros(3, np.float32), np.zeros(2, np.float32), np.zeros(6, np.float32), np.zeros(3, np.float32), True)
    assert rb.tree.get(np.array([2]))[0] == rb.tree.get(np.array([0]))[0] == 5.0
    assert len(rb) == 3
