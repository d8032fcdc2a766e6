"""Moves between picks keep the hand off the belt: no momentum left over from the speed override."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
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
