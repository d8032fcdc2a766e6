"""The three hypervolume computations agree, and match hand-computed values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from training.evaluate import expected_utility, hypervolume, preference_set
from training.runs import rescore


def test_single_point_is_the_box_volume() -> None:
    p = np.array([[0.5, 0.8, 0.9, 0.7, 0.6, 0.4]])
    hv = hypervolume(p, mc_samples=1_000_000)
    assert hv.moocore == pytest.approx(np.prod(p))
    assert hv.pymoo == pytest.approx(np.prod(p))
    assert hv.monte_carlo == pytest.approx(np.prod(p), rel=0.01)


def test_two_points_inclusion_exclusion() -> None:
    a = np.array([0.8, 0.5, 1, 1, 1, 1])
    b = np.array([0.5, 0.8, 1, 1, 1, 1])
    expected = 0.8 * 0.5 + 0.5 * 0.8 - 0.5 * 0.5
    assert hypervolume(np.array([a, b]), mc_samples=0).moocore == pytest.approx(expected)


def test_dominated_points_add_nothing() -> None:
    a = np.array([[0.6] * 6])
    both = np.array([[0.6] * 6, [0.5] * 6])
    assert hypervolume(both, 0).moocore == pytest.approx(hypervolume(a, 0).moocore)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_moocore_pymoo_and_monte_carlo_agree_within_half_a_percent(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0.3, 0.95, size=(20, 6))
    hv = hypervolume(pts, mc_samples=4_000_000, seed=seed)
    assert hv.pymoo == pytest.approx(hv.moocore, rel=1e-9)
    assert hv.max_rel_disagreement < 0.005


def test_preference_set_and_expected_utility() -> None:
    prefs = preference_set(15)
    assert prefs.shape == (15, 6)
    np.testing.assert_allclose(prefs.sum(axis=1), 1.0)
    assert np.all(prefs >= 0)
    pts = np.eye(6)
    # Each unit point serves the weight that favours its objective best.
    assert expected_utility(pts, prefs) == pytest.approx(float(np.mean(prefs.max(axis=1))))


def test_monte_carlo_stays_accurate_for_a_near_zero_front() -> None:
    # A front like a failed run's: most of the unit cube empty, HV ~ 1e-5. Uniform
    # cube samples were 9 % off here at 4e6 samples; the union estimator is not.
    rng = np.random.default_rng(3)
    pts = rng.uniform(0.05, 0.3, size=(15, 6))
    pts[:, 0] *= 0.2
    hv = hypervolume(pts, mc_samples=1_000_000, seed=1)
    assert hv.moocore < 1e-4
    assert hv.max_rel_disagreement < 0.005


def test_rescore_recomputes_stored_metrics(tmp_path: Path) -> None:
    pts = [[0.5, 0.8, 0.9, 0.7, 0.6, 0.4], [0.8, 0.5, 0.9, 0.7, 0.6, 0.4]]
    prefs = [[1 / 6] * 6, [0.5, 0.5, 0, 0, 0, 0]]
    raw = tmp_path / "x_seed0.json"
    raw.write_text(json.dumps({"metrics": {"hypervolume": 99.0}, "front": {"points": pts, "preferences": prefs}}))
    rescore(raw)
    metrics = json.loads(raw.read_text())["metrics"]
    assert metrics["hypervolume"] == pytest.approx(hypervolume(np.array(pts), 0).moocore)
    assert metrics["cardinality"] == 2
    assert metrics["hv_max_rel_disagreement"] < 0.005
