"""Speed-and-separation monitoring: the filter's zone rules, and what the arm does in the cell."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client import layout, specs
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy
from sim_client.controller import Q_REFERENCE
from sim_client.motion import ACCEL_LIMIT, JERK_LIMIT
from sim_client.safety import (
    BRAKE_TIME,
    PROTECTIVE_STOP_TIME,
    REACTION_TIME,
    WARNING_RADIUS,
    filter_action,
    worst_case_tcp_speed,
)

FAST = layout.physical_to_action(np.array([1.0, 40.0, 0.5, 0.04, 0.1]))
SLOW = layout.physical_to_action(np.array([0.4, 40.0, 0.5, 0.04, 0.1]))


def test_far_person_leaves_the_action_alone() -> None:
    v = filter_action(FAST, Q_REFERENCE, person_radius=WARNING_RADIUS + 0.01)
    np.testing.assert_allclose(v.action, FAST)
    assert v.speed_scale == 1.0 and not v.protective_stop and not v.reduced


@pytest.mark.parametrize("radius", [0.6, 0.95, WARNING_RADIUS - 0.01])
def test_warning_field_caps_worst_case_tcp_speed_and_belt(radius: float) -> None:
    v = filter_action(FAST, Q_REFERENCE, person_radius=radius)
    assert v.reduced and not v.protective_stop
    speed = layout.action_to_physical(v.action)[0]
    assert worst_case_tcp_speed(Q_REFERENCE, speed * v.speed_scale) <= specs.REDUCED_TCP_SPEED + 1e-9
    assert v.belt_cap is not None and v.belt_cap < specs.REDUCED_TCP_SPEED


def test_reduced_mode_keeps_a_slower_setting_slower() -> None:
    # The scale is the one that brings full speed down to 250 mm/s, whatever the policy asks.
    fast = filter_action(FAST, Q_REFERENCE, person_radius=0.8)
    slow = filter_action(SLOW, Q_REFERENCE, person_radius=0.8)
    assert fast.speed_scale == pytest.approx(slow.speed_scale)
    assert fast.speed_scale == pytest.approx(specs.REDUCED_TCP_SPEED / worst_case_tcp_speed(Q_REFERENCE, 1.0))


def test_warning_field_reaches_beyond_the_collaborative_zone_by_the_braking_distance() -> None:
    # The braking time is the joints' own: top speed over the acceleration limit, plus
    # the jerk-limited swing of the acceleration from +a to -a.
    assert pytest.approx(np.pi / 8.0 + 2 * 8.0 / 400.0) == BRAKE_TIME
    assert ACCEL_LIMIT[0] == 8.0 and JERK_LIMIT[0] == 400.0 and pytest.approx(np.pi) == specs.JOINT_SPEED_LIMIT
    assert pytest.approx(1.0 + 1.6 * (0.05 + BRAKE_TIME)) == WARNING_RADIUS
    assert WARNING_RADIUS < 1.8  # the person's parking spot: outside, nobody slows the arm


def test_restricted_zone_stops() -> None:
    v = filter_action(FAST, Q_REFERENCE, person_radius=0.3)
    assert v.protective_stop and v.speed_scale == 0.0


def test_non_finite_and_out_of_range_actions_are_bounded() -> None:
    bad = np.array([np.nan, 3.0, -7.0, 0, np.inf], dtype=np.float32)
    v = filter_action(bad, Q_REFERENCE, person_radius=2.0)
    assert np.all(np.isfinite(v.action)) and np.all(np.abs(v.action) <= 1.0)


class _Fast:
    def act(self, obs: np.ndarray) -> np.ndarray:
        return FAST


def test_in_the_cell_the_tcp_is_slow_whenever_the_person_is_in_the_collaborative_zone() -> None:
    # The warning field starts the braking before the person reaches 1.0 m, so inside
    # the zone the measured TCP speed stays at or under 250 mm/s (a small margin for
    # the bound being evaluated at the start of each 50 ms tick).
    cell = Cell(CellConfig(time_cap=40.0))
    stack = DeployedPolicy(cell)
    worst, inside = 0.0, 0
    for seed in (3, 4):
        stack.reset(seed)
        while True:
            out = stack.tick(_Fast())
            if cell.person_radius < specs.COLLABORATIVE_RADIUS:
                inside += 1
                worst = max(worst, cell.tcp_speed)
            if out.result.terminated or out.result.truncated:
                break
    assert inside > 20
    assert worst <= 1.1 * specs.REDUCED_TCP_SPEED


#: Seeds of the worst-moment trials (disjoint from training, selection and test seeds).
WORST_SEEDS = range(7000, 7020)


def _at_the_tcps_fastest(seed: int) -> Cell:
    """A cell at full speed with nobody near, stepped to just past a TCP speed peak above 0.9 m/s."""
    cell = Cell(CellConfig(person_enabled=False))
    cell.reset(seed)
    prev = 0.0
    for _ in range(2000):
        cell.step(FAST)
        if prev > 0.9 and cell.tcp_speed < prev:
            return cell
        prev = cell.tcp_speed
    raise AssertionError(f"seed {seed}: the TCP never went faster than 0.9 m/s")


def _ticks_until(cell: Cell, radius: float, done: float, ticks: int) -> tuple[float | None, list[float]]:
    """Feed a safety-scanner reading of `radius` from now on: the time until the TCP is at or
    under `done` m/s, and the TCP speeds of `ticks` ticks."""
    t0, reached, speeds = cell.time, None, []
    for _ in range(ticks):
        cell.step(FAST, external_radius=radius)
        speeds.append(cell.tcp_speed)
        if reached is None and cell.tcp_speed <= done:
            reached = cell.time - t0
    return reached, speeds


def test_a_person_entering_the_collaborative_zone_at_the_worst_moment_is_met_slow_in_time() -> None:
    # The reading changes when the TCP is at its fastest (1.2-2.2 m/s at full speed).
    # Within REACTION_TIME + BRAKE_TIME it is at or under 250 mm/s, and stays there:
    # the time the warning field's radius is made of.
    worst = 0.0
    for seed in WORST_SEEDS:
        cell = _at_the_tcps_fastest(seed)
        reached, speeds = _ticks_until(cell, 0.8, specs.REDUCED_TCP_SPEED, 40)
        assert reached is not None, f"seed {seed}: never slowed to 250 mm/s"
        worst = max(worst, reached)
        after = speeds[round(reached / cell.cfg.ctrl_dt) :]
        assert max(after) <= 1.1 * specs.REDUCED_TCP_SPEED, f"seed {seed}: {max(after):.3f} m/s after slowing"
    assert worst <= REACTION_TIME + BRAKE_TIME + 1e-9, worst


def test_a_person_entering_the_restricted_zone_brings_the_arm_to_rest_within_the_stop_time() -> None:
    for seed in WORST_SEEDS:
        cell = _at_the_tcps_fastest(seed)
        reached, speeds = _ticks_until(cell, 0.4, 0.01, 30)
        assert reached is not None and reached <= PROTECTIVE_STOP_TIME + 1e-9, (seed, reached)
        # At rest means at rest: no creep back to where the stop began.
        assert max(speeds[round(reached / cell.cfg.ctrl_dt) :]) <= 0.01, seed
        assert cell.protective_stop
