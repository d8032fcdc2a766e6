"""Collisions traced from the default archive's certification, each fixed in the controller.

Set points 7 and 8 of the default run collided on held-out seeds and were removed from
the archive (training/certify.py). Traced with `apo-morl sim sweep`-style episodes, each
collision had a cause in the controller, not in the set point; these episodes replay
them (docs/sim.md, "Recovering from a failed pick").
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy
from sim_client.sweep import _Constant

#: The default run's constant set points 7 (slowest arm) and 8 (fast arm, weakest grip).
SLOW = (-1.0, -0.8886, -0.2747, -1.0, -0.9546)
FAST_WEAK = (0.8133, -0.9954, -0.0611, -1.0, -1.0)


def _episode(action: tuple[float, ...], seed: int) -> Cell:
    cell = Cell(CellConfig())
    runner = DeployedPolicy(cell)
    policy = _Constant(np.array(action, dtype=np.float32))
    runner.reset(seed)
    while True:
        result = runner.tick(policy).result
        if result.terminated or result.truncated:
            return cell


@pytest.mark.parametrize(
    ("action", "seed"),
    [
        # A part further down chosen mid-approach: the joint move to the new hover
        # point, planned from the arm coming down, swept the fingers 7 cm lower, into
        # the belt.
        pytest.param(SLOW, 20014, id="set-point-7-seed-20014"),
        pytest.param(FAST_WEAK, 20036, id="set-point-8-seed-20036"),
    ],
)
def test_a_move_retargeted_low_over_the_belt_rises_instead_of_sweeping_into_it(
    action: tuple[float, ...], seed: int
) -> None:
    cell = _episode(action, seed)
    assert cell.floor_brakes > 0, "the episode no longer overshoots: this test needs another seed"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)


def test_a_given_up_grasp_does_not_carry_the_part_to_the_next_one() -> None:
    # The grasp of a cube stalled; the job was dropped with the fingers still around it,
    # and the next job (a 30 mm prism) closed the jaws to 45 mm: the cube went along and
    # was pressed into the prism. Now the jaws open fully and rise clear first.
    cell = _episode(FAST_WEAK, 20028)
    assert cell.kpi.grasp_failures > 0, "no grasp stalls any more: this test needs another seed"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.placed_ok == 12
