"""The pick-and-place controller that runs under every policy.

Each 20 Hz tick it turns the tracked parts and the policy's set points
(joint speed limits, grip force, belt speed, clearance, release dwell) into a
joint target for the interpolator and a jaw command. Moving parts are picked
in conveyor-tracking fashion: the target pose moves with the belt and the
joint target carries the matching joint velocity. The controller only sees
what a real one would: joint states, jaw width and force, and the camera's
tracks; the cell keeps the ground truth for the KPIs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np
from numpy.typing import NDArray

from sim_client import kinematics as kin
from sim_client import specs
from sim_client.motion import ACCEL_LIMIT, JointInterpolator
from sim_client.perception import Track, classify, station_of

Vec = NDArray[np.float64]

#: Pick window along the belt (base frame y, m): parts are tracked from the belt
#: start; a grasp must complete before Y_PICK_MAX.
Y_TRACK_MIN: Final = specs.BELT_Y_START
Y_PICK_MIN: Final = -0.50
Y_PICK_MAX: Final = 0.48
READY_XY: Final = (specs.BELT_X, -0.30)
READY_Z: Final = 0.16
#: TCP height above the part's supporting surface when gripping: the pad centre
#: row at half the part height, but never so low that the finger tips (15 mm
#: below the TCP) come within 4 mm of the surface.
MIN_GRASP_Z: Final = 0.019
PLACE_GAP: Final = 0.002
FINGER_TIP: Final = 0.015  # finger tips below the TCP, m
JAW_MARGIN: Final = 0.015
CLOSE_SPEED: Final = 0.15  # m/s of jaw opening (RG2: 20-150 mm/s)
OPEN_SPEED: Final = 0.15
OPEN_WIDTH: Final = 0.09
#: Reference joint configuration (elbow up, tool down) that fixes the IK branch.
Q_REFERENCE: Final = np.array([2.5, -1.4, 1.7, -1.8, -1.5708, 0.0])
#: Working range of the base joint: the arm's azimuth stays within +-160 deg of the
#: belt side, so it never sweeps through the rear access gate where people enter.
#: (q1 runs about 170 deg ahead of the TCP azimuth on this branch.)
BASE_WINDOW: Final = (0.18, 5.76)
JOINT_WINDOW: Final = (
    np.array([BASE_WINDOW[0], *([-2 * math.pi] * 5)]),
    np.array([BASE_WINDOW[1], *([2 * math.pi] * 5)]),
)
MIN_TRACK_SAMPLES: Final = 3
BELT_DECEL: Final = 0.5  # m/s^2, the belt's ramp
HOLD_MARGIN: Final = 0.03  # m
#: Extra time the approach point is placed downstream of the predicted meeting point, s.
APPROACH_MARGIN: Final = 0.15
#: Vertical acceleration of the descent onto a part at full speed, m/s^2. At 3.0 a
#: descent at speed 0.95 onto a belt running at 0.35 m/s asked for more braking than
#: the joints give while they also track the belt: the set point went 14 mm below the
#: grasp height and the finger tips hit the belt (seed 70008). 2.0 keeps every descent
#: of that set point within 0.3 mm of the grasp height over 10 seeds.
DESCEND_ACCEL: Final = 2.0
#: Proportional gain of the conveyor-tracking servo, 1/s.
TRACK_GAIN: Final = 6.0
#: A part with another tracked part closer than this (centre to centre, m) is not
#: picked: the open fingers would land on the neighbour.
CROWDED: Final = 0.095
#: The jaws close once they are this close over the tracked part, m.
ALIGN_TOL: Final = 0.0025
#: Longest a grasp may take before it counts as failed, s (a good one takes 0.2-0.3 s).
GRASP_TIMEOUT: Final = 1.0
#: Closes on nothing in one job before it is given up from above, and picks of one part
#: given up before the part is let run off the belt (counted missed). Without them the
#: arm retried one grasp 53 times in 50 s, the belt held, and dipped the finger tips
#: into the belt five times (a constant SPEA2 set point, test seed 61 004).
MAX_EMPTY_CLOSES: Final = 3
MAX_PICK_TRIES: Final = 3
#: Height kept above the grasp height while the jaws are not over the part, m.
UNALIGNED_LIFT: Final = 0.006
#: A descent gives up, rises to the hover height and re-plans the pick when the part
#: has turned this far from the yaw the jaws were set for (rad): a knocked 100 x 30 mm
#: bar turned by 9 degrees no longer fits between jaws open 45 mm, and the finger
#: lands on it (seed 70004 of the default archive's calibration: 45 degrees, 55 N).
YAW_REPLAN: Final = math.radians(5.0)
#: ... or when the part got this far from the jaws (m): re-planning the approach
#: catches up faster than the tracking servo chasing it at hover height.
OFF_REPLAN: Final = 0.08
#: Finger tips at least this far (m) above the parts a move to the ready pose or to a
#: hover point passes, when it overshoots from motion (Cell.step brakes it harder).
#: The smallest clearance a policy can set is 35 mm, so no planned target is below it.
FLOOR_GAP: Final = 0.01
#: A transport goes back up over the parts under it once they need this much (m) more
#: height than it flies at: 30 mm of the smallest clearance are still left below the margin.
RAISE_MARGIN: Final = 0.005
#: Below this TCP speed (m/s) such a transport first rises straight up; above it, it only
#: raises its end point (a crawl under a person is about 0.01 m/s, a transport 0.3-1).
RAISE_SPEED: Final = 0.05
#: Cost that puts last a jaw yaw whose wrist would run out of range during the pick,
#: the points along the pick at which that is checked, and the joint step (rad) between
#: two of them that means the IK had to jump to another turn (see _wrist_runs_out).
WRIST_RUNS_OUT: Final = 100.0
WRIST_CHECKS: Final = 4
WRIST_JUMP: Final = 1.0
#: How far (m) the open fingers reach past half the jaw opening, from the TCP.
FINGER_REACH: Final = 0.026
#: Cost that puts last a jaw yaw whose open fingers would come down on a neighbouring
#: part, and a finger's half-width across the jaw axis (ur5_rg2.xml) with the margin
#: a neighbour's footprint is grown by (see _fingers_land_on).
FINGERS_ON_PART: Final = 100.0
FINGER_HALF_WIDTH: Final = 0.01375
NEIGHBOUR_MARGIN: Final = 0.005


@dataclass
class Settings:
    """The policy's set points for this tick, in physical units."""

    speed: Vec
    grip_force: float
    belt_speed: float
    clearance: float
    dwell: float

    @classmethod
    def from_physical(cls, phys: Vec) -> Settings:
        """From physical set points in layout.ACTION_FIELDS order (one speed for all joints)."""
        s, grip, belt, clearance, dwell = (float(v) for v in phys)
        return cls(np.full(6, s), grip, belt, clearance, dwell)


@dataclass
class Sensed:
    """What the controller reads each tick."""

    t: float
    q_setpoint: Vec
    qd_setpoint: Vec
    tcp_pos: Vec
    jaw_opening: float
    jaw_force: float
    jaw_speed: float
    belt_speed: float
    belt_travel: float
    tracks: dict[int, Track]


@dataclass(frozen=True)
class Obstacle:
    """A tracked part that a joint move's finger tips must pass above (see Cell._overshoots)."""

    x: float
    y: float  # now; it rides the belt at vy
    vy: float
    radius: float  # TCP to part centre, in plan, within which the open fingers are over it, m
    z_min: float  # lowest TCP height over it, m


@dataclass
class Command:
    """Joint target and jaw command for the interpolator and the jaw servo."""

    q_target: Vec
    qd_target: Vec
    jaw_target: float  # jaw opening set point the jaw ramps towards, m
    jaw_rate: float  # m/s
    phase: str
    brake: bool = False
    belt_hold: bool = False  # stop the belt: a part would leave the pick window untaken
    velocity_mode: bool = False  # track qd_target with a velocity-interface trajectory
    min_duration: float = 0.0  # arrive no earlier than this (meeting a moving part)
    settings: Settings | None = None  # the set points in force this tick (some are held; see tick)
    floor: float | None = None  # a move's TCP height (m) it must not overshoot below (see Cell.step)
    keep_above: tuple[Obstacle, ...] = ()  # parts on the belt a move's finger tips must pass above


@dataclass
class Events:
    """Things that happened this tick that the cell turns into KPIs."""

    cycle_started: bool = False
    cycle_time: float | None = None
    classified: tuple[int, int] | None = None  # (part, predicted type)
    released: tuple[int, str, int] | None = None  # (part, station, slot)
    grasp_failed: int | None = None


@dataclass
class _Job:
    part: int
    yaw: float
    dims: Vec
    started: float
    station: str = ""
    slot: int = 0
    q_pick: Vec = field(default_factory=lambda: np.zeros(6))
    stable_ticks: int = 0
    dwell_left: float = 0.0
    lift_target: Vec = field(default_factory=lambda: np.zeros(3))
    lead: float = 0.0  # time until the approach meets the part
    aligned: bool = False
    retreat: bool = False  # rising to re-plan: the part turned or got away
    z_progress: float = 0.0  # s along the descent profile
    z_from: float = 0.0
    z_dur: float = 0.0
    empty_closes: int = 0  # the jaws closed on nothing and the descent was retried
    settings: Settings | None = None  # the per-part set points, chosen when the job starts


def _min_jerk(z0: float, z1: float, tau: float, duration: float) -> tuple[float, float]:
    """Position and velocity of a minimum-jerk move from z0 to z1 at phase tau in [0, 1]."""
    t = min(max(tau, 0.0), 1.0)
    shape = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
    rate = 30.0 * t * t * (1.0 - t) * (1.0 - t) / duration
    return z0 + (z1 - z0) * shape, (z1 - z0) * rate


def _rects_overlap(a: Vec, a_axis: Vec, a_half: Vec, b: Vec, b_axis: Vec, b_half: Vec) -> bool:
    """Whether two rectangles in the plane overlap (separating axes): centre, unit axis, half sizes."""
    a_perp, b_perp = np.array([-a_axis[1], a_axis[0]]), np.array([-b_axis[1], b_axis[0]])
    d = b - a
    for axis in (a_axis, a_perp, b_axis, b_perp):
        ra = a_half[0] * abs(float(a_axis @ axis)) + a_half[1] * abs(float(a_perp @ axis))
        rb = b_half[0] * abs(float(b_axis @ axis)) + b_half[1] * abs(float(b_perp @ axis))
        if abs(float(d @ axis)) > ra + rb:
            return False
    return True


def _fingers_land_on(centre: Vec, yaw: float, jaw: float, others: Sequence[Footprint]) -> bool:
    """Whether a finger, open to `jaw` around a part at `centre` with the jaw axis at `yaw`, overlaps a neighbour.

    The parts ride the belt together, so where they lie relative to each other when
    the pick is planned is where they lie when the fingers come down. Parts further
    than CROWDED apart can still be in the way: the fingers of a cube's grasp with
    the jaws along the belt came down on the end of a 100 mm prism lying 10 cm
    behind it and pressed it into the belt with 57 N (seed 71 012).
    """
    u = np.array([math.cos(yaw), math.sin(yaw)])
    half = np.array([0.5 * FINGER_REACH, FINGER_HALF_WIDTH])
    for side in (-1.0, 1.0):
        finger = centre + side * (0.5 * jaw + 0.5 * FINGER_REACH) * u
        for o in others:
            axis = np.array([math.cos(o.yaw), math.sin(o.yaw)])
            if _rects_overlap(finger, u, half, o.centre, axis, o.half + NEIGHBOUR_MARGIN):
                return True
    return False


@dataclass(frozen=True)
class Footprint:
    """A tracked part's outline on the belt: centre (x, y), yaw of its first axis, half sizes along both."""

    centre: Vec
    yaw: float
    half: Vec

    @classmethod
    def of(cls, tr: Track, travel: float) -> Footprint:
        return cls(np.array(tr.position(travel)), tr.yaw, 0.5 * tr.dims[:2])


class PickPlaceController:
    """State machine: idle, approach, descend, grasp, lift, transport, lower, release, retreat."""

    def __init__(self, ctrl_dt: float) -> None:
        self.ctrl_dt = ctrl_dt
        # Stay on one IK branch (shoulder, elbow up, wrist): a branch switch is a
        # large reconfiguration through the workspace.
        self.branch = kin.branch_of(Q_REFERENCE)
        self.q_ready = self._ik(np.array([*READY_XY, READY_Z]), math.pi / 2, Q_REFERENCE)
        self.reset()

    def reset(self) -> None:
        self.phase = "idle"
        self.job: _Job | None = None
        self.occupancy = dict.fromkeys(specs.STATIONS, 0)
        self.station_height = dict.fromkeys(specs.STATIONS, 0.0)
        self.jaw_target = OPEN_WIDTH
        self.stopped_from: str | None = None
        self.ticks_in_phase = 0
        self.holding = False
        self._q_last = self.q_ready.copy()
        self._phase_speed: Vec | None = None
        self._speed_phase = ""
        self._scale = 1.0
        self.lifts_raised = 0  # lifts re-targeted higher for a part that came into view
        self.transports_raised = 0  # transports sent back up over a part that came into view
        self.failed_picks: dict[int, int] = {}  # part -> picks given up after a failed grasp

    # --- kinematic helpers -------------------------------------------------------
    def _ik(self, pos: Vec, yaw: float, q_ref: Vec) -> Vec:
        q = kin.inverse(kin.tool_down_pose(pos, yaw), q_ref, branch=self.branch, limits=JOINT_WINDOW)
        if q is None:
            raise ValueError(f"pose out of reach: {pos}")
        return q

    def _tool_yaw(
        self,
        part_yaw: float,
        period: float,
        q_ref: Vec,
        pos: Vec,
        track_to: float | None = None,
        fingers: tuple[Vec, float, Sequence[Footprint]] | None = None,
    ) -> float:
        """Jaw axis across the part's width, choosing the symmetric twin that turns the wrist least.

        With `track_to`, a twin whose wrist would run out of its range while the jaws
        follow the part down the belt to y = track_to comes last (`_wrist_runs_out`);
        with `fingers` (the part's centre, the jaw opening, its neighbours' footprints), so
        does one whose open fingers would come down on a neighbour (`_fingers_land_on`).
        """
        base = part_yaw + math.pi / 2
        best, best_cost = base, math.inf
        for k in range(round(2 * math.pi / period)):
            yaw = base + k * period
            q = kin.inverse(kin.tool_down_pose(pos, yaw), q_ref, branch=self.branch, limits=JOINT_WINDOW)
            if q is None:
                continue
            cost = abs(q[5] - q_ref[5]) + 0.1 * float(np.sum(np.abs(q[:5] - q_ref[:5])))
            if track_to is not None and self._wrist_runs_out(q, pos, yaw, track_to):
                cost += WRIST_RUNS_OUT
            if fingers is not None and _fingers_land_on(fingers[0], yaw, fingers[1], fingers[2]):
                cost += FINGERS_ON_PART
            if cost < best_cost:
                best, best_cost = yaw, cost
        return best

    def _wrist_runs_out(self, q: Vec, pos: Vec, yaw: float, track_to: float) -> bool:
        """Whether tracking a part from pos to y = track_to at this yaw takes a joint past its range.

        Following the belt turns the base, and the last wrist joint turns with it to
        hold the jaws' yaw. Started near the end of its +-2 pi range, it reached the
        end in mid-descent, and the nearest solution inside the range was a full turn
        away: the wrist spun back, the time-synchronised joints all lagged, and the
        fingers went 10 mm below the grasp height into the belt (seed 70 080), or a
        pad swung into the part (seed 70 072).
        """
        q_prev = q
        for y in np.linspace(pos[1], max(pos[1], track_to), WRIST_CHECKS)[1:]:
            nxt = kin.inverse(
                kin.tool_down_pose(np.array([pos[0], y, pos[2]]), yaw), q_prev, branch=self.branch, limits=JOINT_WINDOW
            )
            if nxt is None or float(np.max(np.abs(nxt - q_prev))) > WRIST_JUMP:
                return True
            q_prev = nxt
        return False

    def _track_target(self, pos: Vec, yaw: float, vy: float, q_ref: Vec, vz: float = 0.0) -> tuple[Vec, Vec]:
        """Joint target for a pose moving at (0, vy, vz), and its joint velocity."""
        q = self._ik(pos, yaw, q_ref)
        if vy == 0.0 and vz == 0.0:
            return q, np.zeros(6)
        h = 0.02
        q2 = kin.inverse(
            kin.tool_down_pose(pos + np.array([0.0, vy * h, vz * h]), yaw), q, branch=self.branch, limits=JOINT_WINDOW
        )
        return q, (np.zeros(6) if q2 is None else (q2 - q) / h)

    @staticmethod
    def grasp_z(height: float) -> float:
        """TCP height above the supporting surface when gripping a part of this height."""
        return max(0.5 * height, MIN_GRASP_Z)

    @staticmethod
    def hover_z(height: float, clearance: float) -> float:
        """TCP height with the finger tips `clearance` above the top of a part."""
        return height + FINGER_TIP + clearance

    # --- target selection --------------------------------------------------------
    def _choose(self, s: Sensed) -> int | None:
        """The most downstream tracked part that can still be picked in time."""
        best: int | None = None
        best_y = -math.inf
        for i, tr in s.tracks.items():
            if tr.n < MIN_TRACK_SAMPLES or self._let_go(i):
                continue
            _, y = tr.position(s.belt_travel)
            # Where it will be when gripped: about 1.2 s of travel, or, while the line
            # stop holds the belt, only its stopping distance.
            travel = s.belt_speed * 1.2
            if self.holding:
                travel = min(travel, s.belt_speed * s.belt_speed / (2 * BELT_DECEL))
            if y + travel > Y_PICK_MAX or y < Y_TRACK_MIN:
                continue
            if self._crowded(i, tr, s):
                continue
            if y > best_y:
                best, best_y = i, y
        return best

    def _let_go(self, part: int) -> bool:
        """Whether this part failed MAX_PICK_TRIES picks: it is left to run off the belt."""
        return self.failed_picks.get(part, 0) >= MAX_PICK_TRIES

    @staticmethod
    def _crowded(i: int, tr: Track, s: Sensed) -> bool:
        """Another tracked part so close to this one that the open fingers would land on it."""
        x, y = tr.position(s.belt_travel)
        for j, other in s.tracks.items():
            if j == i or other.n < MIN_TRACK_SAMPLES:
                continue
            ox, oy = other.position(s.belt_travel)
            if math.hypot(ox - x, oy - y) < CROWDED:
                return True
        return False

    # --- the tick ----------------------------------------------------------------
    def in_force(self, cfg: Settings) -> Settings:
        """The set points this tick: the policy's, except what a job or a contact phase holds.

        Grip force, clearance and release dwell are chosen per
        part, when the arm commits to it, and held for its whole cycle; the speed is
        held through each contact phase. A policy may change its action every
        decision, but never in the middle of a grasp or a placement.
        """
        job = self.job
        eff = cfg
        if job is not None and job.settings is not None:
            held = job.settings
            eff = replace(
                cfg,
                grip_force=held.grip_force,
                clearance=held.clearance,
                dwell=held.dwell,
            )
        if self._phase_speed is None or self._speed_phase != self.phase:
            self._phase_speed, self._speed_phase = eff.speed.copy(), self.phase
        return replace(eff, speed=self._phase_speed)

    def tick(
        self, s: Sensed, cfg: Settings, interp: JointInterpolator, stop: bool, speed_scale: float = 1.0
    ) -> tuple[Command, Events]:
        """One control tick; the returned command carries the set points in force (`in_force`).

        `speed_scale` is the safety filter's reduction of the speed limit: the
        controller plans its moves (meeting times, the descent profile) with it.
        """
        ev = Events()
        self._scale = speed_scale
        if stop:
            if self.phase != "stopped":
                self.stopped_from = self.phase
                self.phase = "stopped"
            cmd = self._hold(s, brake=True)
            # The line stop keeps watching: parts must not run off while the arm is stopped.
            cmd.belt_hold = self.holding = self._belt_hold(s)
            cmd.settings = self.in_force(cfg)
            return cmd, ev
        if self.phase == "stopped":
            self.phase = self.stopped_from or "idle"
            self.stopped_from = None
        before, job_before = self.phase, self.job
        try:
            cmd = self._step(s, cfg, interp, ev)
        except ValueError:
            # A target out of reach: drop this attempt; the part stays eligible while
            # it is inside the pick window.
            cmd = self._abort(s)
        self.ticks_in_phase = 0 if self.phase != before else self.ticks_in_phase + 1
        cmd.belt_hold = self.holding = self._belt_hold(s)
        cmd.settings = self.in_force(cfg)
        if (self.phase != before or self.job is not job_before) and not cmd.velocity_mode:
            self._start_move(interp)
        self._q_last = cmd.q_target
        return cmd, ev

    @staticmethod
    def _start_move(interp: JointInterpolator) -> None:
        """A new move (a new phase or a new part) starts from how the arm really moves.

        Under the safety filter's speed override the set point keeps the velocity of its
        path in path time (real velocity / rate): at a rate of 0.015 an arm creeping at
        3 mm/s carried 1.8 rad/s of base rotation, and a move re-planned from that state
        (a new approach, an abort to the ready pose) swept the hand 0.3 m downstream and
        80 mm down at full speed the moment the person left (seed 505, a part pressed into
        the belt). The override then applies to the new path as to any other.
        """
        interp.rebase(1.0)

    def _abort(self, s: Sensed) -> Command:
        """The one way out of a pick: forget the job, open the jaws, go back to the ready pose."""
        self.job = None
        self.phase = "idle"
        self.jaw_target = OPEN_WIDTH
        return self._goto(self.q_ready, s)

    def _belt_hold(self, s: Sensed) -> bool:
        """Line-stop logic: hold the belt while an untaken part would run out of the window.

        The belt stops within v^2 / (2 a) at its 0.5 m/s^2 ramp; a part the arm is
        already gripping or lifting does not count.
        """
        if self.phase == "grasp" and self.holding:
            # The jaws are closing on a part the belt was held for: keep it still until
            # it is lifted. Restarting now moves the part under the closing jaws, which
            # the tracking servo follows a tick late (1-3 mm of grasp offset).
            return True
        stop_dist = s.belt_speed * s.belt_speed / (2 * BELT_DECEL) + HOLD_MARGIN
        taking = self.job.part if self.job is not None and self.phase in ("grasp", "lift") else None
        for i, tr in s.tracks.items():
            if i == taking or tr.n < MIN_TRACK_SAMPLES or self._crowded(i, tr, s) or self._let_go(i):
                # A crowded or let-go part is never picked (see _choose): holding the belt
                # for it would hold it for good. It runs off and counts as missed.
                continue
            y = tr.position(s.belt_travel)[1]
            if y <= Y_PICK_MAX and y + stop_dist > Y_PICK_MAX:
                return True
        return False

    def _hold(self, s: Sensed, brake: bool = False) -> Command:
        return Command(s.q_setpoint.copy(), np.zeros(6), self.jaw_target, CLOSE_SPEED, self.phase, brake)

    def _goto(self, q: Vec, s: Sensed) -> Command:
        # On the way back to the ready pose the finger tips stay above every part on the belt.
        tallest = max((float(t.dims[2]) for t in s.tracks.values()), default=0.0)
        floor = self.hover_z(tallest, FLOOR_GAP)
        below = self._parts_below(s)
        return Command(q, np.zeros(6), self.jaw_target, OPEN_SPEED, self.phase, floor=floor, keep_above=below)

    def _parts_below(self, s: Sensed) -> tuple[Obstacle, ...]:
        """The tracked parts a joint move must pass above, finger tips FLOOR_GAP over their tops.

        A joint move bends in Cartesian space: leaving a cube it had hovered over
        for a part further on, the arm sagged 15-25 mm on its way and the open fingers
        pressed the cube into the belt (seeds 70 068, 70 076, 70 080). The floor of the
        part a move goes to does not cover the parts it passes.
        """
        reach = 0.5 * max(self.jaw_target, s.jaw_opening) + FINGER_REACH
        out = []
        for tr in s.tracks.values():
            if tr.n < MIN_TRACK_SAMPLES:
                continue
            x, y = tr.position(s.belt_travel)
            half = 0.5 * math.hypot(float(tr.dims[0]), float(tr.dims[1]))
            out.append(Obstacle(x, y, s.belt_speed, half + reach, self.hover_z(float(tr.dims[2]), FLOOR_GAP)))
        return tuple(out)

    def _meeting_time(
        self, pos: Vec, yaw: float, vy: float, speed: Vec, interp: JointInterpolator, q_ref: Vec
    ) -> float:
        """Time for the arm to reach a part riding the belt at vy (two fixed-point passes).

        The meeting point is never upstream of the pick window: the arm waits there.
        """
        t = 0.0
        for _ in range(2):
            meet = pos + np.array([0.0, vy * t, 0.0])
            meet[1] = max(meet[1], Y_PICK_MIN)
            q = self._ik(meet, yaw, q_ref)
            t = min(interp.duration(q, np.zeros(6), speed), 2.5)
        return t

    def _servo(self, pos: Vec, yaw: float, vy: float, speed: Vec, sensed: Sensed, vz: float = 0.0) -> tuple[Vec, Vec]:
        """Conveyor tracking: velocity feed-forward plus a proportional pull onto the target."""
        q, qd_belt = self._track_target(pos, yaw, vy, sensed.q_setpoint, vz)
        s = np.clip(speed, 0.05, 1.0)
        vmax = s * specs.JOINT_SPEED_LIMIT
        err = q - (sensed.q_setpoint + sensed.qd_setpoint * self.ctrl_dt)
        # Proportional far from the target, square-root braking curve near it, so the
        # commanded speed can always be shed within half the acceleration limit.
        brake = np.sqrt(0.5 * ACCEL_LIMIT * s * np.abs(err))
        # One factor for every joint, so the pull keeps the error's joint-space direction. A
        # limit applied joint by joint bends the Cartesian path: under a near stop (3 % speed,
        # a person 0.45 m away) it walked the finger tips 11 mm sideways during a descent,
        # onto a cube's edge (seed 93 004, docs/sim.md).
        gain = TRACK_GAIN * np.abs(err)
        room = np.minimum(brake, 0.8 * vmax)
        factor = min(1.0, float(np.min(room[gain > 0] / gain[gain > 0], initial=1.0)))
        qd = qd_belt + TRACK_GAIN * err * factor
        # Scale the whole joint velocity, not each joint on its own: clipping one joint
        # bends the Cartesian direction, and under a reduced speed that took the finger
        # tips down into the belt while the arm fell behind a part.
        over = float(np.max(np.abs(qd) / (0.95 * vmax)))
        if over > 1.0:
            qd = qd / over
        return q, qd

    def _step(self, s: Sensed, policy_cfg: Settings, interp: JointInterpolator, ev: Events) -> Command:
        # `remaining` belongs to the target planned last tick: only trust it once the
        # current phase has planned its own target.
        remaining = interp.remaining if self.ticks_in_phase > 0 else math.inf
        held = self.in_force(policy_cfg)
        cfg = replace(held, speed=held.speed * self._scale)
        if self.phase == "idle":
            started = self._start_job(s, cfg, ev)
            if started is not None:
                return started
        if self.phase == "approach":
            first = self._choose(s)
            assert self.job is not None
            if first is not None and first != self.job.part:
                # A part further down the belt would run out first: take that one.
                self._abort(s)
                return self._step(s, policy_cfg, interp, ev)
        if self.phase in ("approach", "descend", "grasp"):
            return self._pick(s, cfg, interp, ev, remaining)
        return self._place(s, cfg, ev, remaining)

    def _start_job(self, s: Sensed, cfg: Settings, ev: Events) -> Command | None:
        """From idle: commit to the part to take next, or wait at the ready pose (returned)."""
        part = self._choose(s)
        if part is None:
            return self._goto(self.q_ready, s)
        tr = s.tracks[part]
        dims = tr.dims
        period = specs.OBJECT_TYPES[classify(dims)].symmetry
        x, y = tr.position(s.belt_travel)
        hover = np.array([x, max(y, Y_PICK_MIN), self.hover_z(dims[2], cfg.clearance)])
        jaw = min(specs.JAW_STROKE, min(dims[0], dims[1]) + JAW_MARGIN)
        others = [Footprint.of(o, s.belt_travel) for j, o in s.tracks.items() if j != part and o.n >= MIN_TRACK_SAMPLES]
        centre = np.array([x, y])
        yaw = self._tool_yaw(tr.yaw, period, s.q_setpoint, hover, Y_PICK_MAX + 0.02, (centre, jaw, others))
        self.job = _Job(part, yaw, dims.copy(), s.t, settings=replace(cfg))
        self.jaw_target = jaw
        self.phase = "approach"
        ev.cycle_started = True
        return None

    def _pick(self, s: Sensed, cfg: Settings, interp: JointInterpolator, ev: Events, remaining: float) -> Command:
        """Approach, descend and grasp: conveyor tracking of the part being taken."""
        job = self.job
        assert job is not None
        tracked = s.tracks.get(job.part)
        if tracked is None:
            # The part left the belt (picked up by accident, knocked off): give up.
            return self._abort(s)
        job.dims = tracked.dims.copy()
        x, y = tracked.position(s.belt_travel)
        gz = self.grasp_z(job.dims[2])
        z = self.hover_z(job.dims[2], cfg.clearance) if self.phase == "approach" else gz
        here = np.array([x, y, z])
        velocity_mode = self.phase != "approach"
        if self.phase == "descend" and (job.retreat or self._must_replan(job, tracked, s, x, y)):
            return self._retreat(s, cfg)
        if self.phase == "approach":
            q, qd = self._approach_target(s, cfg, interp, here), np.zeros(6)
        else:
            q, qd = self._descend_target(s, cfg, x, y, gz)
        if y > Y_PICK_MAX + 0.02:
            # It ran out of the pick window: let it go, from above it if the fingers are down.
            return self._abort(s) if self.phase == "approach" else self._rise_and_abort(s, cfg)
        err_xy = float(np.hypot(s.tcp_pos[0] - x, s.tcp_pos[1] - y))
        err_z = abs(float(s.tcp_pos[2]) - z)
        if self.phase == "approach":
            upstream = float(s.tcp_pos[1]) - y
            settled = remaining < 2 * self.ctrl_dt  # the wrist has turned to the part's yaw too
            if settled and upstream < s.belt_speed / TRACK_GAIN + 0.005 and abs(float(s.tcp_pos[0]) - x) < 0.015:
                self.phase = "descend"
        elif self.phase == "descend" and job.z_progress >= job.z_dur and err_xy < ALIGN_TOL and err_z < 0.002:
            self.phase = "grasp"
            self.jaw_target = -0.06  # squeeze: the servo saturates at the grip force
        elif self.phase == "grasp":
            aborted = self._grasp(s, cfg, ev, gz)
            if aborted is not None:
                return aborted
        rate = CLOSE_SPEED if self.phase == "grasp" else OPEN_SPEED
        # The approach to the hover point keeps the finger tips above the part it goes to.
        if velocity_mode:
            return Command(q, qd, self.jaw_target, rate, self.phase, velocity_mode=True)
        floor = self.hover_z(job.dims[2], FLOOR_GAP)
        return Command(q, qd, self.jaw_target, rate, self.phase, floor=floor, keep_above=self._parts_below(s))

    def _must_replan(self, job: _Job, tr: Track, s: Sensed, x: float, y: float) -> bool:
        """Whether the part turned away from the jaws' yaw, or got far from them, during the descent."""
        period = specs.OBJECT_TYPES[classify(job.dims)].symmetry
        drift = (job.yaw - math.pi / 2 - tr.yaw + period / 2) % period - period / 2
        off = float(np.hypot(s.tcp_pos[0] - x, s.tcp_pos[1] - y))
        return abs(drift) > YAW_REPLAN or off > OFF_REPLAN

    def _rise_and_abort(self, s: Sensed, cfg: Settings) -> Command:
        """Give up a pick with the fingers down beside the part: open fully, rise clear, then abort.

        Aborting in place let the next job set its own jaw width at once: closing to a
        narrower part's width around the cube still between the fingers lifted the cube,
        carried it to the next part and pressed it into that one (seed 20 028).
        """
        self.jaw_target = OPEN_WIDTH
        self.phase = "descend"  # the retreat runs in the descent's branch of _pick
        return self._retreat(s, cfg)

    def _retreat(self, s: Sensed, cfg: Settings) -> Command:
        """Rise straight up to the hover height with the jaws as they are, then give the job up."""
        job = self.job
        assert job is not None
        job.retreat = True
        hover = self.hover_z(job.dims[2], cfg.clearance)
        if float(s.tcp_pos[2]) >= hover - 0.005:
            return self._abort(s)
        up = np.array([float(s.tcp_pos[0]), float(s.tcp_pos[1]), hover])
        q, qd = self._servo(up, job.yaw, 0.0, cfg.speed, s)
        return Command(q, qd, self.jaw_target, OPEN_SPEED, self.phase, velocity_mode=True)

    def _approach_target(self, s: Sensed, cfg: Settings, interp: JointInterpolator, here: Vec) -> Vec:
        """Hover point just downstream of where the part will be when the arm arrives."""
        job = self.job
        assert job is not None
        if job.lead <= 0.0 and s.t - job.started < self.ctrl_dt:
            # The interpolator plays the override itself: estimate with the unreduced speed.
            held = cfg.speed / max(self._scale, 1e-3)
            job.lead = self._meeting_time(here, job.yaw, s.belt_speed, held, interp, s.q_setpoint)
        # The point stays put as the part rides towards it. The offset v / K is where
        # the tracking servo starts from rest without lagging.
        job.lead = max(0.0, job.lead - self.ctrl_dt)
        lead_in = s.belt_speed / TRACK_GAIN
        meet = here + np.array([0.0, s.belt_speed * job.lead + lead_in, 0.0])
        meet[1] = max(meet[1], Y_PICK_MIN)
        return self._ik(meet, job.yaw, s.q_setpoint)

    def _descend_target(self, s: Sensed, cfg: Settings, x: float, y: float, gz: float) -> tuple[Vec, Vec]:
        """Track the part down onto the grasp height along a minimum-jerk height profile.

        Line up over the part at hover height first (with hysteresis, so a wobble of
        the estimate does not bounce the jaws). The profile only advances while the
        jaws are over the part; if the part gets away it pauses, and backs up when
        far off.
        """
        job = self.job
        assert job is not None
        off = float(np.hypot(s.tcp_pos[0] - x, s.tcp_pos[1] - y))
        job.aligned = (job.aligned and off < 0.006) or off < 0.004
        if job.z_dur <= 0.0:
            job.z_from = self.hover_z(job.dims[2], cfg.clearance)
            # Peak acceleration of the profile, 5.77 dz / T^2, kept to DESCEND_ACCEL s.
            sc = float(np.clip(np.mean(cfg.speed[:3]), 0.1, 1.0))
            job.z_dur = max(0.15, math.sqrt(5.77 * abs(job.z_from - gz) / (DESCEND_ACCEL * sc)))
        if self.phase == "descend":
            if job.aligned:
                job.z_progress = min(job.z_dur, job.z_progress + self.ctrl_dt)
            elif off > 0.012:
                job.z_progress = max(0.0, job.z_progress - self.ctrl_dt)
        zt, vz = _min_jerk(job.z_from, gz, job.z_progress / job.z_dur, job.z_dur)
        if not job.aligned:
            # Off the part: stop going down, and keep the finger tips clear of the belt
            # while the servo pulls back over it (a lagging servo would dip them).
            vz = 0.0
            zt = max(zt, gz + UNALIGNED_LIFT)
        if off > 0.012 and float(s.tcp_pos[2]) < zt - 0.005:
            # Lost the part low down (the arm fell behind it, say under a reduced
            # speed): rise straight up first, then catch up at the profile's height.
            up = np.array([float(s.tcp_pos[0]), float(s.tcp_pos[1]), zt])
            return self._servo(up, job.yaw, 0.0, cfg.speed, s)
        # Feed-forward of the target's own velocity, plus a pull on the error between
        # where the target and the set point will be at the tick's end.
        ahead = np.array([x, y + s.belt_speed * self.ctrl_dt, zt])
        return self._servo(ahead, job.yaw, s.belt_speed, cfg.speed, s, vz)

    def _grasp(self, s: Sensed, cfg: Settings, ev: Events, gz: float) -> Command | None:
        """Close on the part: retry the descent if the jaws closed on nothing, lift once the grip holds.

        Returns the command of an abandoned attempt, None otherwise.
        """
        job = self.job
        assert job is not None
        width = min(job.dims[0], job.dims[1])
        closed_on_part = s.jaw_opening < width + 0.004
        if self.ticks_in_phase * self.ctrl_dt > GRASP_TIMEOUT:
            # The jaws stalled on the part's edges (it turned under them): give up this
            # attempt; the part stays on the belt and is taken afresh, yaw and all.
            return self._give_up_grasp(s, cfg, ev)
        if s.jaw_opening < max(width - 0.008, 0.004):
            job.empty_closes += 1
            if job.empty_closes >= MAX_EMPTY_CLOSES:
                # What the camera reports is not what is there: take the part afresh.
                return self._give_up_grasp(s, cfg, ev)
            ev.grasp_failed = job.part
            self.jaw_target = min(specs.JAW_STROKE, width + JAW_MARGIN)
            self.phase = "descend"
            job.z_progress, job.aligned, job.stable_ticks = 0.0, False, 0
        elif closed_on_part and abs(s.jaw_speed) < 0.002 and s.jaw_force > 0.7 * cfg.grip_force:
            job.stable_ticks += 1
            if job.stable_ticks >= 2:
                self.phase = "lift"
                pred = classify(job.dims)
                job.station = station_of(pred)
                job.slot = self.occupancy[job.station]
                ev.classified = (job.part, pred)
                job.lift_target = s.tcp_pos + np.array([0.0, 0.5 * s.belt_speed * 0.4, 0.0])
                job.lift_target[2] = self._transport_z(s, cfg)
        return None

    def _give_up_grasp(self, s: Sensed, cfg: Settings, ev: Events) -> Command:
        """A failed grasp ends the job: open, rise clear, and count it against the part."""
        job = self.job
        assert job is not None
        ev.grasp_failed = job.part
        self.failed_picks[job.part] = self.failed_picks.get(job.part, 0) + 1
        return self._rise_and_abort(s, cfg)

    @staticmethod
    def _tcp_speed(s: Sensed) -> float:
        """Speed (m/s) of the TCP the set point commands."""
        return float(np.linalg.norm(kin.jacobian(s.q_setpoint)[:3] @ s.qd_setpoint))

    def _transport_z(self, s: Sensed, cfg: Settings) -> float:
        """TCP height at which the held part's bottom clears, by the clearance, the parts
        on the belt and those on any station (the way to a rear table passes over a front one)."""
        job = self.job
        assert job is not None
        on_belt = max((float(t.dims[2]) for i, t in s.tracks.items() if i != job.part), default=0.0)
        obstacle = max(on_belt, *self.station_height.values())
        return self.grasp_z(job.dims[2]) + cfg.clearance + obstacle

    def _place(self, s: Sensed, cfg: Settings, ev: Events, remaining: float) -> Command:
        """Lift, transport, lower, release and retreat with the part in the jaws."""
        job = self.job
        assert job is not None
        width = min(job.dims[0], job.dims[1])
        if self.phase in ("lift", "transport", "lower") and s.jaw_opening < max(width - 0.008, 0.004):
            # The part slipped out of the jaws: leave it to the KPIs.
            return self._abort(s)
        gz = self.grasp_z(job.dims[2])
        sx, sy = specs.station_slot(job.station, job.slot) if job.station else (0.0, 0.0)
        place = np.array([sx, sy, gz + PLACE_GAP])
        # Over a station the carried part's bottom clears the tallest part already there.
        above = place + np.array([0.0, 0.0, self.station_height[job.station or "high"] + cfg.clearance])
        # Arrive over the slot no lower than the transport height, so the path never dips.
        above[2] = max(above[2], float(job.lift_target[2]))
        clear = np.array([sx, sy, self.hover_z(job.dims[2], cfg.clearance) + PLACE_GAP])
        rate = CLOSE_SPEED
        if self.phase == "lift":
            # A part that came into view after the grasp (a slow lift, near a person) rides
            # the belt under the held one: rise over it too, and finish the rise first.
            lift_z = self._transport_z(s, cfg)
            raised = lift_z > float(job.lift_target[2]) + 1e-6
            if raised:
                job.lift_target[2] = lift_z
                self.lifts_raised += 1
            q = self._ik(job.lift_target, job.yaw, s.q_setpoint)
            if remaining < 1.5 * self.ctrl_dt and not raised:
                self.phase = "transport"
                # Set down with the jaws along y whatever the part's symmetry: the slot
                # rows leave room for the open fingers only in that direction.
                job.yaw = self._tool_yaw(specs.PLACE_YAW, math.pi, s.q_setpoint, above)
        elif self.phase == "transport" and self._transport_z(s, cfg) > float(job.lift_target[2]) + RAISE_MARGIN:
            # A part came into view under the carried one: fly higher. A slow arm (a person
            # near held it low over the belt for seconds) first rises straight up over it, as
            # a lift does. A fast one keeps its move, only to a higher end: a straight rise
            # planned from full speed overshoots in joint space, and it swept the gripper
            # down onto the table (seed 20 019).
            lift_z = self._transport_z(s, cfg)
            self.transports_raised += 1
            if self._tcp_speed(s) < RAISE_SPEED:
                job.lift_target = np.array([s.tcp_pos[0], s.tcp_pos[1], lift_z])
                self.phase = "lift"
                q = self._ik(job.lift_target, job.yaw, s.q_setpoint)
            else:
                job.lift_target[2] = lift_z
                above[2] = max(above[2], lift_z)
                q = self._ik(above, job.yaw, s.q_setpoint)
        elif self.phase == "transport":
            q = self._ik(above, job.yaw, s.q_setpoint)
            if remaining < 1.5 * self.ctrl_dt:
                self.phase = "lower"
                job.dwell_left = -1.0
        elif self.phase == "lower":
            q = self._ik(place, job.yaw, s.q_setpoint)
            if remaining < 0.5 * self.ctrl_dt:
                if job.dwell_left < 0:
                    job.dwell_left = cfg.dwell
                job.dwell_left -= self.ctrl_dt
                if job.dwell_left <= 0:
                    self.phase = "release"
                    self.jaw_target = min(specs.JAW_STROKE, width + JAW_MARGIN)
                    self.occupancy[job.station] += 1
                    self.station_height[job.station] = max(self.station_height[job.station], float(job.dims[2]))
        elif self.phase == "release":
            q, rate = self._ik(place, job.yaw, s.q_setpoint), OPEN_SPEED
            if s.jaw_opening >= width + 0.008:
                self.phase = "retreat"
                ev.cycle_time = s.t - job.started
                ev.released = (job.part, job.station, job.slot)
        elif self.phase == "retreat":
            q, rate = self._ik(clear, job.yaw, s.q_setpoint), OPEN_SPEED
            if remaining < 1.5 * self.ctrl_dt:
                self.job = None
                self.phase = "idle"
        else:
            raise AssertionError(f"unknown phase {self.phase}")
        return Command(q, np.zeros(6), self.jaw_target, rate, self.phase)
