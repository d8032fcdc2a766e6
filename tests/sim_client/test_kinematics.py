"""The MJCF arm is the DH arm, and the closed-form IK inverts it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim_client import kinematics as kin
from sim_client import specs
from sim_client.cell import Cell


def test_mujoco_tcp_matches_dh_forward_kinematics(cell: Cell) -> None:
    m, d = cell.model, cell.data
    rng = np.random.default_rng(0)
    base = np.array([0.0, 0.0, specs.BASE_HEIGHT])
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 6)
        d.qpos[cell._arm_qadr] = q
        mujoco.mj_kinematics(m, d)
        t = kin.forward(q)
        tcp = m.site("tcp").id
        np.testing.assert_allclose(d.site_xpos[tcp] - base, t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(d.site_xmat[tcp].reshape(3, 3), t[:3, :3], atol=1e-9)


def test_ik_recovers_random_configurations() -> None:
    rng = np.random.default_rng(1)
    for _ in range(300):
        q = rng.uniform(-np.pi, np.pi, 6)
        pose = kin.forward(q)
        for _, sol in kin.inverse_branches(pose):
            np.testing.assert_allclose(kin.forward(sol), pose, atol=1e-9)
        back = kin.inverse(pose, q, branch=kin.branch_of(q))
        assert back is not None
        np.testing.assert_allclose(back, q, atol=1e-7)


def test_ik_refuses_unreachable_pose() -> None:
    far = kin.tool_down_pose(np.array([1.5, 0.0, 0.0]), 0.0)
    assert kin.inverse(far, np.zeros(6)) is None


def test_jacobian_matches_finite_differences() -> None:
    q = np.array([2.3, -1.2, 1.5, -1.9, -1.5, 0.4])
    jac = kin.jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        num = (kin.forward(q + dq)[:3, 3] - kin.forward(q - dq)[:3, 3]) / (2 * h)
        np.testing.assert_allclose(jac[:3, i], num, atol=1e-7)


@pytest.mark.parametrize("station", specs.STATIONS)
def test_every_station_slot_is_reachable_tool_down(station: str) -> None:
    from sim_client.controller import JOINT_WINDOW, Q_REFERENCE

    branch = kin.branch_of(Q_REFERENCE)
    for slot in range(len(specs.STATION_SLOTS[station])):
        x, y = specs.station_slot(station, slot)
        for z in (0.02, 0.2):
            q = kin.inverse(
                kin.tool_down_pose(np.array([x, y, z]), np.pi / 2), Q_REFERENCE, branch=branch, limits=JOINT_WINDOW
            )
            assert q is not None, (station, slot, z)
