"""The A2 preference rule: floor, sum and the direction of change."""

from __future__ import annotations

import numpy as np
import pytest

from training.preferences import A2Rule, AdaptivePreferences, project_to_simplex_with_floor, sample_episode_weights


@pytest.mark.parametrize("seed", range(20))
def test_projection_keeps_floor_and_sum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    raw = rng.normal(0, 1, 6)
    w = project_to_simplex_with_floor(raw, 0.05)
    assert w.sum() == pytest.approx(1.0)
    assert np.all(w >= 0.05 - 1e-12)


def test_projection_leaves_valid_weights_alone() -> None:
    w = np.array([0.3, 0.2, 0.2, 0.1, 0.1, 0.1])
    np.testing.assert_allclose(project_to_simplex_with_floor(w, 0.05), w)


def test_a2_moves_weight_to_the_lagging_objective() -> None:
    prefs = AdaptivePreferences(A2Rule(thresholds=(0.7,) * 6))
    for _ in range(30):
        prefs.observe(np.array([0.9, 0.9, 0.9, 0.9, 0.9, 0.2]))  # safety lags far behind
    before = prefs.weights.copy()
    uniform = np.full(6, 1 / 6)
    for _ in range(5):
        prefs.update(uniform)
    after = prefs.weights
    assert after[5] > before[5]
    assert np.all(after[:5] < before[:5] + 1e-12)
    assert after.sum() == pytest.approx(1.0) and np.all(after >= 0.05 - 1e-12)


def test_a2_pulls_towards_the_context() -> None:
    prefs = AdaptivePreferences(A2Rule(beta=0.0))
    prefs.observe(np.full(6, 0.75))
    ctx = np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
    for _ in range(20):
        w = prefs.update(ctx)
    np.testing.assert_allclose(w, ctx, atol=1e-3)


def test_history_is_exponentially_weighted() -> None:
    prefs = AdaptivePreferences(A2Rule(history=50))
    prefs.observe(np.zeros(6))
    prefs.observe(np.ones(6))
    np.testing.assert_allclose(prefs.performance, np.full(6, 2 / 51))


def test_episode_weights_are_valid() -> None:
    rng = np.random.default_rng(0)
    prefs = AdaptivePreferences()
    sources = set()
    for _ in range(50):
        w, src = sample_episode_weights(rng, prefs, 0.5)
        sources.add(src)
        assert w.sum() == pytest.approx(1.0) and np.all(w >= 0.05 - 1e-12)
    assert sources == {"a2", "uniform"}
