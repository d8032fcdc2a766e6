"""Speed-and-separation monitoring: the filter's zone rules, and what the arm does in the cell."""

from __future__ import annotations

import numpy as np
import pytest

from sim_client import layout, specs
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy
from sim_client.controller import Q_REFERENCE
from sim_client.safety import WARNING_RADIUS, filter_action, worst_case_tcp_speed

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
    assert WARNING_RADIUS > specs.COLLABORATIVE_RADIUS
    assert pytest.approx(1.0 + 1.6 * (0.05 + 0.25)) == WARNING_RADIUS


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
