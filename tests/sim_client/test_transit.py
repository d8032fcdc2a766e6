"""Moves between picks keep the hand off the belt: no momentum left over from the speed override, a transit floor."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sim_client import kinematics as kin
from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.controller import (
    PickPlaceController,
)
from sim_client.motion import JointInterpolator
from sim_client.runner import run_episode
from sim_client.sweep import _Constant

#: Full speed, the slowest while a person is within 1.5 m (tests/sim_client/test_objectives.py).
FAST = layout.physical_to_action(np.array([1.0, 40.0, 0.3, 0.04, 0.1]))


def test_a_new_move_under_the_speed_override_starts_from_the_arms_real_velocity() -> None:
    # Seed 505: an approach planned at full speed creeps at 1.5 % under the override
    # while the person is near; the controller switches to another part, then gives the
    # approach up. Each new move must start from the 3 mm/s the arm really has, not from
    # the 1.8 rad/s of base rotation its old path had in path time: that momentum swept
    # the fingers through a part on the belt at 8.5 s when the person left.
    cell = Cell(CellConfig(time_cap=10.0))
    ctl, interp = cell.controller, cell.interp
    starts: list[tuple[float, float, float]] = []
    tick = ctl.tick

    def watched(*args: Any, **kw: Any) -> Any:
        before = (ctl.phase, ctl.job)
        cmd, ev = tick(*args, **kw)
        if (ctl.phase, ctl.job) != before and not cmd.velocity_mode and ctl.phase != "stopped":
            starts.append((cell.time, float(np.max(np.abs(interp._vel_path))), float(np.max(np.abs(interp.vel)))))
        return cmd, ev

    ctl.tick = watched  # type: ignore[method-assign]
    result = run_episode(cell, _Constant(FAST, slow_near_people=True), 505)
    assert result.kpis["collisions"] == 0
    assert any(6.0 < t < 8.5 for t, _, _ in starts)
    for t, path_speed, real_speed in starts:
        assert path_speed == pytest.approx(real_speed, abs=1e-9), t


def test_the_transit_floor_alone_keeps_the_fingers_off_the_parts_on_the_belt(monkeypatch: pytest.MonkeyPatch) -> None:
    # The same episode without the fresh start above: the moves re-planned from the old
    # path's momentum would dip through a part (a 50-130 N press); the transit floor
    # replaces each one that dips by a detour over the parts.
    monkeypatch.setattr(PickPlaceController, "_start_move", staticmethod(lambda interp: None))
    cell = Cell(CellConfig(time_cap=10.0))
    result = run_episode(cell, _Constant(FAST, slow_near_people=True), 505)
    assert cell.controller.detours > 0
    assert result.kpis["collisions"] == 0


def test_tcp_positions_is_forward_kinematics_in_one_batch() -> None:
    qs = np.random.default_rng(0).uniform(-3.0, 3.0, (20, 6))
    expected = np.array([kin.forward(q)[:3, 3] for q in qs])
    np.testing.assert_allclose(kin.tcp_positions(qs), expected, atol=1e-12)


def test_the_probed_path_is_the_path_the_interpolator_then_plays() -> None:
    ctl = PickPlaceController(0.05)
    interp = JointInterpolator()
    interp.reset(ctl.q_ready)
    target = ctl._ik(np.array([0.50, 0.30, 0.10]), 1.0, ctl.q_ready)
    speed = np.full(6, 0.7)
    probe = interp.probe_path(target, np.zeros(6), speed, 5)
    duration = interp.plan(target, np.zeros(6), speed)
    n = 24
    pos, vel, acc = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
    interp.sample((np.arange(n) + 1) * duration / n, pos, vel, acc)  # pos[11] is half way
    np.testing.assert_allclose(probe[0], ctl.q_ready, atol=1e-12)
    np.testing.assert_allclose(probe[-1], target, atol=1e-9)
    np.testing.assert_allclose(probe[2], pos[11], atol=1e-9)
