"""Collisions traced from the default archive's certification and assessment, each fixed in the cell.

Set points 7 and 8 of the default run collided on held-out seeds and were removed from
the archive (training/certify.py); set points 2 and 13 collided on the assessment's
fresh seeds; a set point of the interim comparison collided on test seed 60 007, one
of a sweep's set points on seed 93 004, and a SPEA2 set point of the comparison on test
seed 61 004. Traced with `apo-morl sim sweep`-style episodes, each collision had a cause
in the controller (or, for 61 004, in the cell's part accounting), not in the set point;
these episodes replay them (docs/sim.md, "Recovering from a failed pick", "Passing over
parts", "The wrist's range", "A part that comes into view during a transport", "The
servo's direction", "A part on its side").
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
#: Set points 2 (the fastest arm) and 13 of the default run.
FASTEST = (1.0, -0.8249, 0.0455, -0.9995, -0.8885)
MIDDLE = (-0.0930, -0.7740, 0.2191, -1.0, -1.0)
#: Set point 11 of the default run (the slowest arm, wear first), as its ONNX graph gives it.
SLOWEST = (-0.9990000128746033, -0.8967347741127014, -0.36679336428642273, -0.9960976839065552, -0.9990000128746033)
#: Set point 6 of the default run (slow arm, precision and wear first), as its ONNX graph gives it.
SLOW_PRECISE = (-0.9990000128746033, -0.6037798523902893, -0.18455281853675842, -0.9990000128746033, -0.854904294013977)
#: Set point 5 of the comparison's training seed 1 (slow arm, 35 mm clearance, belt at 0.44 m/s).
SLOW_LOW = (-0.958, -0.600, 0.694, -1.0, -0.674)
#: Set point 3 of the default run of 2026-12-25 at cecf304 (medium speed, weakest grip, belt slow).
MEDIUM_WEAK = (0.16878405213356018, -1.0, -0.5607458353042603, -1.0, -1.0)
#: Set point 8 of SPEA2's training seed 0 in the comparison (slowest arm, belt at 0.38 m/s).
SLOW_FAST_BELT = (-0.93195696, -0.81948045, 0.41540604, 0.31636253, 0.09474703)
#: Point 34 of `apo-morl sim sweep --points 40 --seeds 6 --seed 93000` (fast arm, strong grip).
FAST_STRONG = (0.9855743646621704, -0.6715487241744995, -0.5087021589279175, 0.4766080379486084, -0.4593378007411957)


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


@pytest.mark.parametrize(
    ("action", "seed"),
    [
        # The arm hovered over a cube it then could not take in time and left it for
        # another part; the joint move sagged 25-35 mm on its way, still over the cube
        # riding along under it, and the open fingers pressed it into the belt (83 N,
        # 98 N, 68 N).
        pytest.param(FASTEST, 70068, id="set-point-2-seed-70068"),
        pytest.param(MIDDLE, 70076, id="set-point-13-seed-70076"),
        pytest.param(MIDDLE, 70080, id="set-point-13-seed-70080"),
    ],
)
def test_a_move_passes_above_the_parts_under_its_path(action: tuple[float, ...], seed: int) -> None:
    cell = _episode(action, seed)
    assert cell.floor_brakes > 0, "no move dips towards a part any more: this test needs another seed"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)


@pytest.mark.parametrize(
    ("action", "seed"),
    [
        # The wrist's last joint reached the end of its range while the jaws followed the
        # part down the belt: the set point spun it back a full turn in mid-descent and
        # the fingers went 10 mm below the grasp height into the belt (seed 70 080), or a
        # pad swung into the part (seed 70 072).
        pytest.param(FASTEST, 70080, id="set-point-2-seed-70080"),
        pytest.param(MIDDLE, 70072, id="set-point-13-seed-70072"),
        # The same spin made the grasp of a cube stall (the jaws closed while the wrist
        # still turned), and the given-up grasp carried the cube to the next part. The
        # rise before giving a grasp up is tested on its own in test_controller.py.
        pytest.param(FAST_WEAK, 20028, id="set-point-8-seed-20028"),
    ],
)
def test_the_wrist_keeps_within_its_range_while_following_a_part(action: tuple[float, ...], seed: int) -> None:
    cell = Cell(CellConfig())
    runner = DeployedPolicy(cell)
    policy = _Constant(np.array(action, dtype=np.float32))
    runner.reset(seed)
    worst = 0.0  # the largest wrist turn between set point and target while tracking a part
    while True:
        result = runner.tick(policy).result
        cmd = cell._last_cmd
        if cell.controller.phase in ("descend", "grasp") and cmd is not None:
            worst = max(worst, abs(float(cmd.q_target[5] - cell.interp.pos[5])))
        if result.terminated or result.truncated:
            break
    assert worst < 0.5, f"the wrist's target was {worst:.2f} rad from its set point during a pick"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.placed_ok == 12


def test_the_fingers_do_not_come_down_on_a_neighbouring_part() -> None:
    # The belt held, a cube at the end of the pick window and a 100 mm prism lying along
    # the belt 10 cm behind it: the jaws closed along the belt, and the rear finger came
    # down on the prism's end and pressed it into the belt with 57 N. The jaws now close
    # across the belt there (test_controller.py has the geometry).
    cell = _episode(SLOWEST, 71012)
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)


def test_a_lift_rises_over_a_part_that_comes_into_view_under_it() -> None:
    # A person at 0.85 m slowed the lift of a 30 mm prism to 4 s. Its height was set at
    # the grasp, when the camera saw no other part, so the prism's bottom cleared only the
    # belt; a cube that entered meanwhile rode into it, was pushed off the belt with it to
    # the medium table and lay in the next slot, and the next prism came down on the cube.
    cell = _episode(SLOW_PRECISE, 72020)
    assert cell.controller.lifts_raised > 0, "no lift sees a new part any more: this test needs another seed"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.placed_ok == 12


def test_a_descent_under_a_near_stop_stays_over_the_part() -> None:
    # A person 0.45 m away held the arm at 3 % speed through a whole descent onto a cube
    # (fast arm, strong grip). The servo limited each joint's pull on its own, which bent
    # the path: the finger tips walked 11 mm sideways and the right finger came down on
    # the cube's edge (35 N, sweep seed 93 004). The pull now keeps the error's direction.
    cell = _episode(FAST_STRONG, 93004)
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.placed_ok == 12


@pytest.mark.parametrize(
    ("action", "seed"),
    [
        # Only the held part was tracked at the lift, so the transport flew 54 mm high. A
        # person stood within 0.78 m for 3.5 s and the arm crawled while the belt ran on;
        # a part arrived under it, and when the person left the arm went on at full speed
        # and its finger pressed the part into the belt with 41 N (test seed 60 007 of the
        # comparison, since retired). A slow transport now rises straight up over it first.
        pytest.param(SLOW_LOW, 60007, id="slow-transport-seed-60007"),
        # The first version of that rise turned a full-speed transport into a straight
        # rise at once; planned from 0.6 m/s, the joint move overshot and swept the
        # gripper down onto the table (certification seed 20 019). A fast transport now
        # only raises its end point.
        pytest.param(MEDIUM_WEAK, 20019, id="fast-transport-seed-20019"),
    ],
)
def test_a_transport_rises_over_a_part_that_comes_into_view_under_it(action: tuple[float, ...], seed: int) -> None:
    cell = _episode(action, seed)
    assert cell.controller.transports_raised > 0, "no transport sees a new part any more: this test needs another seed"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.placed_ok == 12


def test_a_part_knocked_onto_its_side_beside_the_jaws_is_seen_as_it_lies() -> None:
    # A 60 x 50 x 30 mm prism fell onto its side, 50 mm tall, beside the open jaws. The
    # cell called a part "held" when its centre was 8 mm above its nominal half height
    # near the TCP, so it called this one held: the camera stopped tracking it, and the
    # arm closed on its stale upright footprint 53 times in 50 s, with the finger tips in
    # the belt five times (test seed 61 004 of the comparison). "Held" now compares with
    # the half height of the pose the part is in.
    cell = Cell(CellConfig())
    runner = DeployedPolicy(cell)
    policy = _Constant(np.array(SLOW_FAST_BELT, dtype=np.float32))
    runner.reset(61004)
    on_side = 0  # ticks a part lay on its side on the belt, tracked
    while True:
        result = runner.tick(policy).result
        for p in cell.parts:
            if p.state == "belt" and abs(cell.part_pose(p.index)[2][2, 2]) < 0.5 and p.index in cell.tracks:
                on_side += 1
        if result.terminated or result.truncated:
            break
    assert on_side > 0, "no part lies on its side any more: this test needs another seed"
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.grasp_failures == 0
    assert cell.kpi.placed_ok >= 10
