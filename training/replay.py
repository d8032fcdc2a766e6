"""Prioritised experience replay (proportional, sum tree) for vector-reward transitions."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


class SumTree:
    """Binary tree of priorities: O(log n) update and prefix-sum sampling."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        size = 1
        while size < capacity:
            size *= 2
        self.size = size
        self.tree = np.zeros(2 * size)

    def update(self, idx: NDArray[np.int64], priority: NDArray[np.float64]) -> None:
        """Set leaf priorities, then recompute the affected parents level by level."""
        j = np.asarray(idx, dtype=np.int64) + self.size
        self.tree[j] = priority
        j = np.unique(j // 2)
        while j[0] >= 1:
            self.tree[j] = self.tree[2 * j] + self.tree[2 * j + 1]
            if j[0] == 1:
                break
            j = np.unique(j // 2)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def find(self, values: NDArray[np.float64]) -> NDArray[np.int64]:
        """Leaf indices whose prefix-sum interval contains each value (all values at once)."""
        v = np.asarray(values, dtype=np.float64).copy()
        j = np.ones(len(v), dtype=np.int64)
        while j[0] < self.size:
            left = self.tree[2 * j]
            go_right = v > left
            v = np.where(go_right, v - left, v)
            j = 2 * j + go_right
        return j - self.size

    def get(self, idx: NDArray[np.int64]) -> NDArray[np.float64]:
        return np.asarray(self.tree[idx + self.size])


class PrioritizedReplay:
    """Transitions (s, a, r in R^6, s', done, k) sampled in proportion to priority^alpha.

    r is the discounted sum of k rewards (k = 1 for one-step transitions) and s'
    the state k decisions later, so the target bootstraps with gamma^k.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        rew_dim: int,
        alpha: float = 0.6,
        eps: float = 1e-3,
        seed: int = 0,
    ) -> None:
        self.capacity = capacity
        self.alpha = alpha
        self.eps = eps
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.rew = np.zeros((capacity, rew_dim), np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.steps = np.ones(capacity, np.float32)
        self.tree = SumTree(capacity)
        self.max_priority = 1.0
        self.pos = 0
        self.full = False
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(
        self,
        obs: NDArray[np.float32],
        act: NDArray[np.float32],
        rew: NDArray[np.float32],
        next_obs: NDArray[np.float32],
        done: bool,
        steps: int = 1,
    ) -> None:
        i = self.pos
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = obs, act, rew, next_obs, float(done)
        self.steps[i] = steps
        # New transitions get the highest priority seen, so each is replayed at least once soon.
        self.tree.update(np.array([i]), np.array([self.max_priority**self.alpha]))
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def sample(
        self, batch: int, beta: float
    ) -> tuple[dict[str, NDArray[np.float32]], NDArray[np.int64], NDArray[np.float32]]:
        """A batch, its indices and importance-sampling weights (max-normalised)."""
        n = len(self)
        total = self.tree.total
        # Stratified: one draw per equal slice of the total priority mass.
        bounds = np.linspace(0.0, total, batch + 1)
        values = self.rng.uniform(bounds[:-1], bounds[1:])
        idx = np.minimum(self.tree.find(values), n - 1)
        p = self.tree.get(idx) / total
        w = (n * np.maximum(p, 1e-12)) ** (-beta)
        w = (w / w.max()).astype(np.float32)
        data = {
            "obs": self.obs[idx],
            "act": self.act[idx],
            "rew": self.rew[idx],
            "next_obs": self.next_obs[idx],
            "done": self.done[idx],
            "steps": self.steps[idx],
        }
        return data, idx, w

    def update_priorities(self, idx: NDArray[np.int64], td_error: NDArray[np.float64]) -> None:
        pr = np.abs(td_error) + self.eps
        self.max_priority = max(self.max_priority, float(pr.max()))
        self.tree.update(idx, pr**self.alpha)
