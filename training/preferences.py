"""Preference weights during training: per-episode sampling and the A2 adaptation rule.

A2 (the article's rule, made concrete; docs/training.md):
    w <- alpha * w + (1 - alpha) * w_context + beta * gap,  gap_i = (theta_i - p_i) / theta_i
then every w_i >= floor and sum(w) = 1. p_i is the exponentially weighted average
of objective i's episode score over about the last `history` episodes and theta_i
its threshold, so objectives that lag their threshold gain weight. w_context
comes from a production context drawn each episode (policy_store.context).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from policy_store.context import EnergyPrice, ProductionContext, context_weights
from sim_client.layout import N_OBJECTIVES

Weights = NDArray[np.float64]


def project_to_simplex_with_floor(w: NDArray[np.floating], floor: float) -> Weights:
    """Closest-in-spirit valid weights: non-negative, every entry >= floor, sum 1.

    Entries below the floor are pinned to it and the rest rescaled proportionally,
    repeated until nothing falls below (water filling).
    """
    v = np.clip(np.nan_to_num(np.asarray(w, dtype=np.float64), nan=0.0), 0.0, None)
    n = v.size
    if floor * n > 1.0:
        raise ValueError(f"floor {floor} too large for {n} weights")
    if v.sum() <= 0:
        return np.full(n, 1.0 / n)
    fixed = np.zeros(n, dtype=bool)
    out = v / v.sum()
    for _ in range(n):
        free = ~fixed
        budget = 1.0 - floor * fixed.sum()
        mass = v[free].sum()
        out = np.where(fixed, floor, v * (budget / mass if mass > 0 else 0.0))
        low = free & (out < floor)
        if not low.any():
            break
        fixed |= low
    out = np.where(fixed, floor, out)
    return out / out.sum()


@dataclass(frozen=True)
class A2Rule:
    """Constants of the A2 preference update."""

    alpha: float = 0.7
    """smoothing towards the previous weights."""
    beta: float = 0.1
    """step on the normalised performance gap."""
    floor: float = 0.05
    """minimum weight of every objective."""
    history: int = 50
    """span (episodes) of the exponentially weighted performance average."""
    thresholds: tuple[float, ...] = (0.75, 0.75, 0.75, 0.75, 0.75, 0.75)
    """target episode score of each objective."""


@dataclass
class AdaptivePreferences:
    """State of the A2 rule across episodes."""

    rule: A2Rule = field(default_factory=A2Rule)
    weights: Weights = field(default_factory=lambda: np.full(N_OBJECTIVES, 1.0 / N_OBJECTIVES))
    performance: Weights = field(default_factory=lambda: np.zeros(N_OBJECTIVES))
    episodes: int = 0

    def observe(self, scores: NDArray[np.floating]) -> None:
        """Fold one episode's objective scores into the weighted history."""
        a = 2.0 / (self.rule.history + 1)
        s = np.asarray(scores, dtype=np.float64)
        self.performance = s.copy() if self.episodes == 0 else (1 - a) * self.performance + a * s
        self.episodes += 1

    def update(self, w_context: NDArray[np.floating]) -> Weights:
        """One A2 step; returns the new adaptive weights."""
        r = self.rule
        theta = np.asarray(r.thresholds)
        gap = np.clip((theta - self.performance) / theta, -1.0, 1.0)
        raw = r.alpha * self.weights + (1 - r.alpha) * np.asarray(w_context) + r.beta * gap
        self.weights = project_to_simplex_with_floor(raw, r.floor)
        return self.weights


def random_context(rng: np.random.Generator) -> ProductionContext:
    """A production context drawn uniformly over the shift, as the trainer's curriculum."""
    hour = float(rng.uniform(0, 24))
    price: EnergyPrice = "peak" if 8 <= hour < 16 else ("off_peak" if hour >= 22 or hour < 6 else "normal")
    return ProductionContext(
        demand_ratio=float(rng.uniform(0.6, 1.5)),
        energy_price=price,
        quality_audit=bool(rng.random() < 0.2),
        maintenance_due=bool(rng.random() < 0.2),
        people_present=bool(rng.random() < 0.3),
        hour=hour,
    )


def sample_episode_weights(
    rng: np.random.Generator, prefs: AdaptivePreferences, p_adaptive: float
) -> tuple[Weights, str]:
    """Weights for the next episode: the A2 weights (after a context step) or a uniform draw."""
    if rng.random() < p_adaptive:
        return prefs.update(context_weights(random_context(rng))), "a2"
    w = project_to_simplex_with_floor(rng.dirichlet(np.ones(N_OBJECTIVES)), prefs.rule.floor)
    return w, "uniform"
