"""The pick-and-place state machine on hand-made inputs: one abort path, held set points, no stalls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_client import kinematics as kin
from sim_client.controller import (
    GRASP_TIMEOUT,
    JOINT_WINDOW,
    MAX_EMPTY_CLOSES,
    MAX_PICK_TRIES,
    OPEN_WIDTH,
    Y_PICK_MAX,
    Events,
    PickPlaceController,
    Sensed,
    Settings,
    _Job,
)
from sim_client.motion import JointInterpolator
from sim_client.perception import Track

DT = 0.05
CUBE = np.array([0.05, 0.05, 0.05])


def _settings(speed: float = 0.8, clearance: float = 0.04, grip: float = 40.0) -> Settings:
    return Settings(np.full(6, speed), grip, 0.3, clearance, 0.1)


def _sensed(ctl: PickPlaceController, tracks: dict[int, Track], t: float = 1.0) -> Sensed:
    return Sensed(
        t=t,
        q_setpoint=ctl.q_ready.copy(),
        qd_setpoint=np.zeros(6),
        tcp_pos=np.array([0.56, -0.3, 0.025]),
        jaw_opening=0.055,
        jaw_force=0.0,
        jaw_speed=0.0,
        belt_speed=0.0,
        belt_travel=0.0,
        tracks=tracks,
    )


def _grasping(part: int = 3) -> PickPlaceController:
    ctl = PickPlaceController(DT)
    ctl.phase = "grasp"
    ctl.job = _Job(part, 0.0, CUBE.copy(), 0.0, settings=_settings())
    ctl.jaw_target = -0.06  # squeezing
    return ctl


def _track(x: float, y: float) -> Track:
    tr = Track()
    for _ in range(5):
        tr.update(x, y, 0.0, CUBE, 0.0)
    return tr


def test_losing_the_part_during_the_grasp_opens_the_jaws() -> None:
    ctl = _grasping()
    cmd, _ = ctl.tick(_sensed(ctl, tracks={}), _settings(), JointInterpolator(), stop=False)
    assert ctl.phase == "idle" and ctl.job is None
    assert ctl.jaw_target == OPEN_WIDTH and cmd.jaw_target == OPEN_WIDTH


def test_a_target_out_of_reach_during_the_grasp_opens_the_jaws() -> None:
    ctl = _grasping()
    far = {3: _track(3.0, 0.0)}  # 3 m away: the IK has no solution
    sensed = _sensed(ctl, tracks=far)
    sensed.tcp_pos = np.array([3.0, 0.0, 0.025])  # over it, so the servo aims there
    cmd, _ = ctl.tick(sensed, _settings(), JointInterpolator(), stop=False)
    assert ctl.phase == "idle" and ctl.job is None
    assert ctl.jaw_target == OPEN_WIDTH and cmd.jaw_target == OPEN_WIDTH


def test_a_stalled_grasp_opens_rises_clear_of_the_part_then_gives_up() -> None:
    ctl = _grasping()
    tracks = {3: _track(0.56, -0.3)}
    interp = JointInterpolator()
    interp.reset(ctl.q_ready)
    ticks = 0
    while ctl.phase == "grasp":
        cmd, ev = ctl.tick(_sensed(ctl, tracks), _settings(), interp, stop=False)
        ticks += 1
        assert ticks * DT <= GRASP_TIMEOUT + 2 * DT
    assert ev.grasp_failed == 3
    # Fingers still down beside the part (TCP at 25 mm): open fully and go straight up
    # before the job is dropped, so the next job cannot close the jaws around this part.
    assert ctl.jaw_target == OPEN_WIDTH and cmd.jaw_target == OPEN_WIDTH
    assert ctl.job is not None and ctl.job.retreat and cmd.velocity_mode
    hover = ctl.hover_z(CUBE[2], _settings().clearance)
    low = _sensed(ctl, tracks)
    ctl.tick(low, _settings(), interp, stop=False)
    assert ctl.job is not None, "gave the job up with the fingers still low"
    high = _sensed(ctl, tracks)
    high.tcp_pos = np.array([0.56, -0.3, hover])
    cmd, _ = ctl.tick(high, _settings(), interp, stop=False)
    assert ctl.job is None and ctl.phase == "idle" and cmd.jaw_target == OPEN_WIDTH


def _close_on_nothing(ctl: PickPlaceController, tracks: dict[int, Track], interp: JointInterpolator) -> Events:
    """One grasp whose jaws shut to 2 mm: the part is not where the camera said."""
    ctl.phase = "grasp"
    sensed = _sensed(ctl, tracks)
    sensed.jaw_opening = 0.002
    _, ev = ctl.tick(sensed, _settings(), interp, stop=False)
    return ev


def test_jaws_that_keep_closing_on_nothing_give_the_part_up_and_do_not_hold_the_belt_for_it() -> None:
    # A prism knocked onto its side was still tracked upright: the jaws closed on its
    # stale footprint 53 times in 50 s, the belt held, and the finger tips dipped into
    # the belt five times (test seed 61 004). Now a job ends after MAX_EMPTY_CLOSES
    # empty closes, and a part after MAX_PICK_TRIES such jobs runs off the belt.
    ctl = _grasping()
    tracks = {3: _track(0.56, Y_PICK_MAX - 0.01)}  # at the end of the window: the belt holds for it
    interp = JointInterpolator()
    interp.reset(ctl.q_ready)
    for attempt in range(MAX_EMPTY_CLOSES - 1):
        ev = _close_on_nothing(ctl, tracks, interp)
        assert ev.grasp_failed == 3 and ctl.phase == "descend", f"attempt {attempt}"
        assert ctl.job is not None and not ctl.job.retreat, "gave up before the last retry"
    ev = _close_on_nothing(ctl, tracks, interp)
    assert ev.grasp_failed == 3
    assert ctl.job is not None and ctl.job.retreat and ctl.jaw_target == OPEN_WIDTH
    assert ctl.failed_picks == {3: 1}
    for tries in range(2, MAX_PICK_TRIES + 1):
        ctl.job = _Job(3, 0.0, CUBE.copy(), 0.0, settings=_settings())
        for _ in range(MAX_EMPTY_CLOSES):
            _close_on_nothing(ctl, tracks, interp)
        assert ctl.failed_picks == {3: tries}
    ctl.job, ctl.phase = None, "idle"
    assert ctl._choose(_sensed(ctl, tracks)) is None, "a part that failed every pick is chosen again"
    assert not ctl._belt_hold(_sensed(ctl, tracks)), "the belt is held for a part that is never picked"
    fresh = {**tracks, 4: _track(0.56, 0.0)}
    assert ctl._choose(_sensed(ctl, fresh)) == 4, "the next part is not taken"


def test_a_part_that_runs_out_of_the_window_under_the_fingers_is_left_from_above() -> None:
    ctl = _grasping()
    ctl.phase = "descend"
    ctl.jaw_target = 0.065
    y = Y_PICK_MAX + 0.03  # past the end of the pick window, under the jaws
    sensed = _sensed(ctl, {3: _track(0.56, y)})
    sensed.tcp_pos = np.array([0.56, y, 0.05])
    cmd, _ = ctl.tick(sensed, _settings(), JointInterpolator(), stop=False)
    assert ctl.job is not None and ctl.job.retreat and cmd.velocity_mode
    assert cmd.jaw_target == OPEN_WIDTH


def test_per_part_set_points_are_held_for_the_whole_job() -> None:
    ctl = _grasping()
    held = ctl.in_force(_settings(clearance=0.12, grip=100.0))
    assert held.clearance == pytest.approx(0.04) and held.grip_force == pytest.approx(40.0)
    ctl.job = None
    free = ctl.in_force(_settings(clearance=0.12, grip=100.0))
    assert free.clearance == pytest.approx(0.12) and free.grip_force == pytest.approx(100.0)


def test_the_speed_is_held_through_a_phase_and_follows_the_policy_at_the_next() -> None:
    ctl = PickPlaceController(DT)
    ctl.phase = "transport"
    first = ctl.in_force(_settings(speed=0.5)).speed
    later = ctl.in_force(_settings(speed=1.0)).speed
    np.testing.assert_allclose(later, first)
    ctl.phase = "lower"
    np.testing.assert_allclose(ctl.in_force(_settings(speed=1.0)).speed, 1.0)


def test_the_jaw_yaw_chosen_for_a_pick_leaves_the_wrist_room_to_follow_the_part() -> None:
    # The last wrist joint near the top of its +-2 pi range (a day of picks can leave it
    # there): the twin that turns it least would run out of range while the jaws follow
    # the part down the belt, and the nearest solution inside the range is a full turn away.
    ctl = PickPlaceController(DT)
    q_ref = ctl.q_ready.copy()
    q_ref[5] = 6.1
    hover = np.array([0.56, -0.1, 0.08])
    end = Y_PICK_MAX + 0.02

    def wrist_along_the_belt(yaw: float) -> list[float]:
        q = kin.inverse(kin.tool_down_pose(hover, yaw), q_ref, branch=ctl.branch, limits=JOINT_WINDOW)
        assert q is not None
        out = []
        for y in np.linspace(hover[1], end, 12):
            q = kin.inverse(
                kin.tool_down_pose(np.array([hover[0], y, hover[2]]), yaw), q, branch=ctl.branch, limits=JOINT_WINDOW
            )
            assert q is not None
            out.append(float(q[5]))
        return out

    least_turn = ctl._tool_yaw(0.0, math.pi, q_ref, hover)
    chosen = ctl._tool_yaw(0.0, math.pi, q_ref, hover, track_to=end)
    assert max(np.abs(np.diff(wrist_along_the_belt(least_turn)))) > math.pi  # the wrist would spin a full turn
    steps = np.abs(np.diff(wrist_along_the_belt(chosen)))
    assert max(steps) < 0.3, steps
    # The same jaw axis across the part: the twins are half a turn apart.
    assert abs(math.remainder(chosen - least_turn, math.pi)) < 1e-9


def test_the_jaws_do_not_open_onto_a_neighbouring_part() -> None:
    # A cube with a 100 mm prism lying along the belt behind it, their centres further
    # apart than CROWDED, so the cube may be taken. The jaw yaw that turns the wrist
    # least closes the jaws along the belt, and its rear finger would come down on the
    # end of the prism (seed 71 012: 57 N into the belt); its twin a quarter turn away
    # closes them across the belt.
    prism = np.array([0.1, 0.03, 0.03])

    def yaw_chosen(neighbour: bool) -> float:
        ctl = PickPlaceController(DT)
        tracks = {0: _track(0.6, 0.0)}
        if neighbour:
            tr = Track()
            for _ in range(5):
                tr.update(0.6, -0.098, math.pi / 2, prism, 0.0)
            tracks[1] = tr
        ctl._start_job(_sensed(ctl, tracks), _settings(), Events())
        assert ctl.job is not None and ctl.job.part == 0  # not too crowded to take
        return ctl.job.yaw

    assert abs(math.sin(yaw_chosen(neighbour=False))) > 0.99  # alone: the jaws close along the belt (y)
    assert abs(math.cos(yaw_chosen(neighbour=True))) > 0.99  # beside the prism: across it (x)


@pytest.mark.parametrize("speed", [0.03, 0.3, 1.0])
def test_the_servo_pulls_along_the_error_in_joint_space(speed: float) -> None:
    # A descent with a wrist turn: the joints' errors differ in size. Limiting each joint's pull on its own
    # bent the path; under a near stop (3 %) it walked the finger tips 11 mm sideways, onto a
    # cube's edge (seed 93 004). The pull keeps the error's direction, within every joint's limit.
    ctl = PickPlaceController(DT)
    sensed = _sensed(ctl, tracks={})
    start = kin.forward(ctl.q_ready)[:3, 3]
    q, qd = ctl._servo(start - np.array([0.0, 0.0, 0.12]), 0.0, 0.0, np.full(6, speed), sensed)
    err = q - sensed.q_setpoint
    assert np.ptp(np.abs(err)) > 0.05, "the joints' errors should differ for this test to mean anything"
    cos = float(qd @ err / (np.linalg.norm(qd) * np.linalg.norm(err)))
    assert cos > 0.99999, f"the pull left the error's direction (cos {cos:.6f})"
    assert np.all(np.abs(qd) <= 0.8 * max(speed, 0.05) * math.pi + 1e-9)
