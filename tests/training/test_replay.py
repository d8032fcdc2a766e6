"""Prioritised replay samples in proportion to priority^alpha and corrects with IS weights; n-step assembly."""

from __future__ import annotations

import numpy as np

from training.apo_morl import NStep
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


def _run_nstep(n: int, length: int, terminated: bool) -> PrioritizedReplay:
    rb = PrioritizedReplay(32, obs_dim=1, act_dim=1, rew_dim=6, seed=0)
    steps = NStep(rb, n, gamma=0.5)
    for t in range(length):
        end = t == length - 1
        obs, nxt = np.full(1, t, np.float32), np.full(1, t + 1, np.float32)
        steps.add(obs, np.zeros(1, np.float32), np.full(6, t + 1, np.float32), nxt, terminated and end, end=end)
    return rb


def test_n_step_returns_sum_discounted_rewards_and_bootstrap_n_on() -> None:
    rb = _run_nstep(n=3, length=5, terminated=False)
    assert len(rb) == 5
    # From t=0: r = 1 + 0.5 * 2 + 0.25 * 3, bootstrapping from state 3 with gamma^3.
    assert rb.rew[0, 0] == 1 + 0.5 * 2 + 0.25 * 3
    assert (rb.next_obs[0, 0], rb.steps[0], rb.done[0]) == (3, 3, 0)
    # The tail at a truncation keeps its bootstrap over the steps left.
    assert rb.rew[4, 0] == 5 and (rb.next_obs[4, 0], rb.steps[4], rb.done[4]) == (5, 1, 0)
    assert rb.rew[3, 0] == 4 + 0.5 * 5 and rb.steps[3] == 2


def test_n_step_tail_at_a_terminal_state_does_not_bootstrap() -> None:
    rb = _run_nstep(n=3, length=4, terminated=True)
    assert len(rb) == 4
    np.testing.assert_array_equal(rb.done[:4], [0, 1, 1, 1])
    np.testing.assert_array_equal(rb.steps[:4], [3, 3, 2, 1])


def test_one_step_is_the_plain_transition() -> None:
    rb = _run_nstep(n=1, length=3, terminated=True)
    np.testing.assert_array_equal(rb.rew[:3, 0], [1, 2, 3])
    np.testing.assert_array_equal(rb.steps[:3], [1, 1, 1])
    np.testing.assert_array_equal(rb.next_obs[:3, 0], [1, 2, 3])
