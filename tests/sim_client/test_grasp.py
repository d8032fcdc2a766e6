"""Parts are held by pad friction alone, and a grip too weak for the acceleration slips."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim_client import kinematics as kin
from sim_client import specs
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.scripted import scripted_action


def _cell_holding_a_part() -> tuple[Cell, int]:
    cell = Cell(CellConfig(person_enabled=False))
    cell.reset(1000)
    action = scripted_action()
    for _ in range(2000):
        cell.step(action)
        job = cell.controller.job
        if cell.controller.phase == "transport" and job is not None and cell.parts[job.part].state == "held":
            return cell, job.part
    raise AssertionError("the scripted controller never lifted a part")


def _offset_in_tool(cell: Cell, part: int) -> np.ndarray:
    d = cell.data
    rot = d.site_xmat[cell._tcp].reshape(3, 3)
    return rot.T @ (d.xpos[cell._obj_body[part]] - d.site_xpos[cell._tcp])


def _fast_lift(cell: Cell, part: int, grip_force: float, accel: float) -> float:
    """Accelerate the TCP straight up at `accel`; return how far the part moved in the jaws (m)."""
    m, d = cell.model, cell.data
    m.actuator_forcerange[cell._jaw_act] = (-grip_force, grip_force)
    d.ctrl[6] = -0.06  # keep squeezing
    # Let the new force limit settle before the move.
    for _ in range(100):
        mujoco.mj_step(m, d)
    start = _offset_in_tool(cell, part)
    q = d.qpos[cell._arm_qadr].copy()
    pose = kin.forward(q)
    yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
    dt = m.opt.timestep
    duration = 0.12
    for k in range(int(duration / dt) + 100):
        t = min(k * dt, duration)
        target = pose[:3, 3] + np.array([0.0, 0.0, 0.5 * accel * t * t])
        qk = kin.inverse(kin.tool_down_pose(target, yaw), q)
        assert qk is not None
        q = qk
        d.ctrl[:6] = q
        mujoco.mj_step(m, d)
    return float(np.linalg.norm(_offset_in_tool(cell, part) - start))


def test_model_has_no_welds_or_equalities() -> None:
    m = Cell().model
    assert m.neq == 0
    for i in range(12):
        assert m.jnt_type[m.body_jntadr[m.body(f"obj_{i}").id]] == mujoco.mjtJoint.mjJNT_FREE


def test_held_part_is_constrained_by_contacts_only() -> None:
    cell, part = _cell_holding_a_part()
    d, m = cell.data, cell.model
    pad_contacts = 0
    for i in range(d.ncon):
        c = d.contact[i]
        names = {m.geom(int(c.geom[0])).name, m.geom(int(c.geom[1])).name}
        if f"obj_{part}" in names:
            other = (names - {f"obj_{part}"}).pop()
            assert other.startswith("pad_"), f"a held part touches {other}"
            pad_contacts += 1
    assert pad_contacts >= 4
    allowed = {
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
        int(mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT),
        int(mujoco.mjtConstraint.mjCNSTR_LIMIT_TENDON),
    }
    assert {int(t) for t in d.efc_type} <= allowed


def test_nominal_grip_holds_through_a_fast_move() -> None:
    cell, part = _cell_holding_a_part()
    moved = _fast_lift(cell, part, grip_force=40.0, accel=8.0)
    assert moved < 0.002, f"part moved {1000 * moved:.2f} mm in a 40 N grip"


def test_grip_below_coulomb_minimum_slips() -> None:
    cell, part = _cell_holding_a_part()
    mass = specs.OBJECT_TYPES[specs.OBJECT_BODY_TYPES[part]].mass
    accel = 8.0
    f_min = specs.min_grip_force(mass, accel)
    assert 0.0 < f_min < specs.GRIP_FORCE_RANGE[0], "the Coulomb minimum sits below the RG2 20 N floor"
    moved = _fast_lift(cell, part, grip_force=0.5 * f_min, accel=accel)
    assert moved > 0.005, f"part moved only {1000 * moved:.2f} mm at half the Coulomb minimum force"


@pytest.mark.parametrize("accel", [2.0, 8.0])
def test_coulomb_minimum_formula(accel: float) -> None:
    # 2 mu F >= m (g + a): the two pads share the load.
    f = specs.min_grip_force(0.125, accel, mu=0.6)
    assert 2 * 0.6 * f == pytest.approx(0.125 * (9.81 + accel))


def _turn_part(cell: Cell, part: int, angle: float) -> None:
    """Turn a part about the vertical by `angle` (rad), as a knock from a finger would."""
    qa = cell._obj_qadr[part]
    q = cell.data.qpos[qa + 3 : qa + 7].copy()
    turn = np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, turn, q)
    cell.data.qpos[qa + 3 : qa + 7] = out
    mujoco.mj_forward(cell.model, cell.data)


@pytest.mark.parametrize(("seed", "degrees"), [(1000, 60.0), (1001, 60.0), (1002, 40.0)])
def test_a_part_turned_under_the_descending_jaws_is_re_picked_not_pressed(seed: int, degrees: float) -> None:
    # Seed 70004 of the default archive's calibration: a bar knocked 45 degrees
    # came back under jaws still set for its old yaw, and a finger tip pressed it
    # into the belt at 55 N. Without the re-plan these three cases press a part
    # (81-117 N) or lose it.
    cell = Cell(CellConfig(person_enabled=False))
    cell.reset(seed)
    action = scripted_action()
    turned: int | None = None
    for _ in range(1200):
        job = cell.controller.job
        if turned is None and cell.controller.phase == "descend" and job is not None and job.z_progress == 0.0:
            turned = job.part
            _turn_part(cell, turned, np.radians(degrees))
        cell.step(action)
        if turned is not None and cell.parts[turned].state in ("placed", "missed", "dropped", "misrouted"):
            break
    assert turned is not None, "the scripted controller never descended onto a part"
    assert cell.kpi.collisions == 0, cell.kpi.collision_kinds
    assert cell.parts[turned].state == "placed", cell.parts[turned].state


def test_a_fast_descent_onto_a_moving_belt_stops_at_the_grasp_height() -> None:
    # The default archive's fastest constant set point (speed 0.95, belt 0.35 m/s) on
    # seed 70008: a descent profile at 3 m/s^2 asked for more deceleration than the
    # joints give while they also track the belt; the set point overshot the grasp
    # height by 14 mm and the finger tips hit the belt at 132 N.
    fast = np.array([0.8464, -0.4736, 0.2265, -0.9922, -0.2951])
    cell = Cell(CellConfig())
    cell.reset(70008)
    lowest = math.inf
    descents = 0
    for _ in range(1400):
        tick = cell.step(fast)
        job = cell.controller.job
        if cell.controller.phase in ("descend", "grasp") and job is not None:
            descents += cell.controller.ticks_in_phase == 0 and cell.controller.phase == "descend"
            z = kin.forward(cell.interp.pos)[2, 3]
            lowest = min(lowest, z - cell.controller.grasp_z(job.dims[2]))
        if tick.terminated or tick.truncated:
            break
    assert descents >= 10
    assert lowest > -0.002, f"the set point went {-lowest * 1000:.1f} mm below the grasp height"
    assert cell.kpi.collisions == 0, cell.kpi.collision_kinds


def test_a_rolled_over_cube_is_grasped_without_pressing_it_into_the_belt() -> None:
    """Issue 11, seed 70 009: the default archive's set point g09, the person nearby.

    The reduced speed slowed the arm while its fingers were down beside a cube on the
    moving belt; the cube ran into a finger and rolled onto a side face. The camera
    read the heading of the cube's now vertical x axis as its yaw, the jaws came down
    40 degrees off, and the finger pressed the cube into the belt with 86 N (a
    collision). Read by its footprint, the cube is taken cleanly. The servo's fix of
    2026-12-25 keeps the fingers off that cube, so the episode no longer rolls it by
    itself: every cube is laid on a side face as it enters the belt instead.
    """
    from sim_client.control import DeployedPolicy
    from sim_client.sweep import _Constant

    cell = Cell(CellConfig())
    runner = DeployedPolicy(cell)
    policy = _Constant(np.array([-0.093, -0.774, 0.219, -0.999, -0.999], dtype=np.float32))
    runner.reset(70009)
    cubes = {p.index for p in cell.parts if len(set(np.round(p.spec.dims, 4))) == 1}
    rolled: set[int] = set()
    stood: set[int] = set()  # cubes seen on the belt with their x axis vertical
    while True:
        for p in cell.parts:
            if p.index in rolled and p.state == "belt" and abs(cell.part_pose(p.index)[2][2, 0]) > 0.9:
                stood.add(p.index)
            if p.index in cubes and p.index not in rolled and p.state == "belt":
                a = cell._obj_qadr[p.index]
                w, z = cell.data.qpos[a + 3], cell.data.qpos[a + 6]  # the spawn yaw's half angle
                c = math.sqrt(0.5)  # a quarter turn about the cube's y axis, after the yaw: its x axis stands up
                cell.data.qpos[a + 3 : a + 7] = (w * c, -z * c, w * c, z * c)
                rolled.add(p.index)
        result = runner.tick(policy).result
        if result.terminated or result.truncated:
            break
    assert len(stood) >= 3, f"only {len(stood)} cubes rode the belt on a side face: too few to test anything"
    assert all(cell.parts[i].state == "placed" for i in stood), [cell.parts[i].state for i in stood]
    assert cell.kpi.collisions == 0, dict(cell.kpi.collision_kinds)
    assert cell.kpi.placed_ok >= 10
