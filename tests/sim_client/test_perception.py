"""The geometric classifier and its accuracy under measurement noise."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client import specs
from sim_client.perception import Track, classify


def _accuracy(sigma: float, n: int = 4000, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    ok = 0
    for k in range(n):
        t = k % len(specs.OBJECT_TYPES)
        dims = np.array(specs.OBJECT_TYPES[t].dims) + rng.normal(0, sigma, 3)
        ok += classify(dims) == t
    return ok / n


def test_nominal_shapes_classify_exactly() -> None:
    for i, t in enumerate(specs.OBJECT_TYPES):
        assert classify(np.array(t.dims)) == i
        # The footprint's orientation does not matter: L and W may come swapped.
        length, width, height = t.dims
        assert classify(np.array([width, length, height])) == i


def test_accuracy_at_the_sensor_noise_is_near_perfect() -> None:
    assert _accuracy(0.002) >= 0.999


def test_accuracy_degrades_with_noise() -> None:
    accs = [_accuracy(s) for s in (0.002, 0.008, 0.015)]
    assert accs[0] > accs[1] > accs[2]
    assert accs[2] < 0.9


def test_track_averages_noise_in_belt_coordinates() -> None:
    rng = np.random.default_rng(1)
    tr = Track()
    true_b = -0.5
    travel = 0.0
    for _ in range(40):
        travel += 0.015
        tr.update(0.56 + rng.normal(0, 0.002), true_b + travel + rng.normal(0, 0.002), 0.3, np.zeros(3), travel)
    _x, y = tr.position(travel)
    assert abs(y - (true_b + travel)) < 0.0015
    assert tr.yaw == pytest.approx(0.3)
