"""The geometric classifier and its accuracy under measurement noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim_client import specs
from sim_client.perception import DIMS_JUMP, Track, classify, visible_pose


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


def _rot(*euler_deg: float) -> np.ndarray:
    """World-from-body rotation for extrinsic x, y, z angles in degrees."""
    return Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()


def test_an_upright_part_is_seen_with_its_yaw_and_nominal_dims() -> None:
    dims = specs.OBJECT_TYPES[2].dims
    yaw, seen = visible_pose(_rot(0, 0, 37), dims)
    assert math.degrees(yaw) == pytest.approx(37)
    assert seen == dims


def test_a_part_on_its_side_is_seen_by_its_footprint_and_its_standing_height() -> None:
    # The short thin prism rolled onto its long side (about body x): the 25 mm width
    # now stands up and the 15 mm height lies across the belt.
    length, width, height = specs.OBJECT_TYPES[3].dims
    yaw, seen = visible_pose(_rot(90, 0, 20), (length, width, height))
    assert math.degrees(yaw) == pytest.approx(20)
    assert seen == (length, height, width)


def test_a_cube_tipped_onto_a_face_is_seen_with_the_yaw_of_its_footprint() -> None:
    # Tipped about body y then turned by 14 degrees about the vertical: body x stands
    # up, so its heading (what the camera used to report) says nothing.
    rot = _rot(0, 90, 0) @ np.eye(3)
    rot = _rot(0, 0, -14) @ rot
    yaw, seen = visible_pose(rot, (0.05, 0.05, 0.05))
    # The footprint of a cube repeats every quarter turn.
    off = (math.degrees(yaw) + 14 + 45) % 90 - 45
    assert off == pytest.approx(0, abs=1e-6)
    assert seen == (0.05, 0.05, 0.05)


def test_track_restarts_its_dims_and_yaw_when_the_part_falls_onto_another_face() -> None:
    tr = Track()
    before = np.array([0.07, 0.025, 0.015])
    after = np.array([0.07, 0.015, 0.025])
    assert np.linalg.norm(after - before) > DIMS_JUMP
    for _ in range(30):
        tr.update(0.5, 0.0, 0.1, before, 0.0)
    for _ in range(3):
        tr.update(0.5, 0.0, 0.6, after, 0.0)
    np.testing.assert_allclose(tr.dims, after)
    # The yaw starts again from the new face's reading instead of averaging it in.
    assert tr.yaw == pytest.approx(0.6)


def test_track_noise_does_not_restart_the_dims() -> None:
    rng = np.random.default_rng(3)
    tr = Track()
    dims = np.array(specs.OBJECT_TYPES[3].dims)
    for _ in range(2000):
        tr.update(0.5, 0.0, 0.1, dims + rng.normal(0, 0.002, 3), 0.0)
    assert tr.dims_n == 2000
