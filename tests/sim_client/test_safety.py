"""Speed-and-separation monitoring on the action."""

from __future__ import annotations

import numpy as np

from sim_client import layout, specs
from sim_client.controller import Q_REFERENCE
from sim_client.safety import filter_action, worst_case_tcp_speed

FAST = layout.physical_to_action(np.array([1.0] * 6 + [40, 0.5, 0.04, 0.1]))


def test_far_person_leaves_the_action_alone() -> None:
    v = filter_action(FAST, Q_REFERENCE, person_radius=1.5)
    np.testing.assert_allclose(v.action, FAST)
    assert v.speed_scale == 1.0 and not v.protective_stop and not v.reduced


def test_collaborative_zone_caps_tcp_speed_and_belt() -> None:
    v = filter_action(FAST, Q_REFERENCE, person_radius=0.8)
    assert v.reduced and not v.protective_stop
    phys = layout.action_to_physical(v.action)
    bound = worst_case_tcp_speed(Q_REFERENCE, phys[:6] * v.speed_scale)
    assert bound <= specs.REDUCED_TCP_SPEED + 1e-9
    assert v.belt_cap is not None and v.belt_cap < specs.REDUCED_TCP_SPEED


def test_restricted_zone_stops() -> None:
    v = filter_action(FAST, Q_REFERENCE, person_radius=0.3)
    assert v.protective_stop and v.speed_scale == 0.0


def test_non_finite_and_out_of_range_actions_are_bounded() -> None:
    bad = np.array([np.nan, 3.0, -7.0, 0, 0, 0, 0, 0, 0, np.inf], dtype=np.float32)
    v = filter_action(bad, Q_REFERENCE, person_radius=2.0)
    assert np.all(np.isfinite(v.action)) and np.all(np.abs(v.action) <= 1.0)
