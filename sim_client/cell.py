"""The sorting cell, driven tick by tick without Gymnasium.

`Cell.step(action)` runs one 50 ms control tick: arrivals, the person, the belt,
the camera, the pick-and-place controller, then `n_substeps` MuJoCo steps with
the interpolated joint set points, and finally the KPIs. Parts are held by the
pads' contact friction only; nothing is welded, constrained or teleported once
it is on the belt.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import mujoco
import numpy as np
from numpy.typing import NDArray

from sim_client import kinematics as kin
from sim_client import layout, specs
from sim_client import person as person_mod
from sim_client.config import SCENE_XML, CellConfig
from sim_client.controller import Command, Obstacle, PickPlaceController, Sensed, Settings
from sim_client.kpis import KpiAccumulator
from sim_client.motion import ACCEL_LIMIT, JERK_LIMIT, JointInterpolator
from sim_client.perception import Camera, Track, visible_pose
from sim_client.safety import SafetyVerdict, bound_action, filter_action

Vec = NDArray[np.float64]

ARM_JOINTS: Final = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
#: Copper-loss coefficients R / (k_t G)^2 of the joint drives, W / (N m)^2.
COPPER_LOSS: Final = np.array([0.012, 0.012, 0.012, 0.05, 0.05, 0.05])
GRIPPER_PEAK_POWER: Final = 20.0  # W at 120 N (RG2 datasheet peak)
BELT_DRAG: Final = 30.0  # N of belt drive resistance
TORQUE_LIMIT: Final = np.array(specs.JOINT_TORQUE_LIMIT)
#: Geoms whose distance to the person is the separation.
SEPARATION_GEOMS: Final = (
    "upper_arm",
    "elbow_joint",
    "forearm",
    "wrist1",
    "wrist2",
    "wrist3",
    "gripper_housing",
    "finger_right",
    "finger_left",
)
OBJECT_CONTYPE: Final = 1
OBJECT_CONAFFINITY: Final = 1 | 2 | 4 | 8 | 32
#: Cosine of the tilt (10 degrees) up to which a part counts as upright.
UPRIGHT: Final = math.cos(math.radians(10.0))
#: Quiet time after which a collision monitor firing again counts as a new event, s.
COLLISION_GAP: Final = 0.25
#: A move's planned path is checked against its floor only while the TCP is this
#: close (m) above it, at this many points.
OVERSHOOT_WATCH: Final = 0.12
OVERSHOOT_SAMPLES: Final = 8
RISE_SPEED: Final = 0.1  # m/s
#: How far (m) past the belt's edge the open fingers reach from the TCP.
FLOOR_REACH: Final = 0.05
PARTS_STATES: Final = ("queued", "belt", "held", "free", "placed", "misrouted", "dropped", "missed")


@dataclass
class Part:
    """Ground truth of one part."""

    index: int
    type_index: int
    state: str = "queued"
    arrival: float = math.inf
    spawn_x: float = 0.0
    spawn_yaw: float = 0.0
    free_since: float = 0.0
    target: tuple[str, int] | None = None  # (station, slot) it was released at

    @property
    def spec(self) -> specs.ObjectType:
        return specs.OBJECT_TYPES[self.type_index]


@dataclass
class TickResult:
    reward: NDArray[np.float64]
    scores: NDArray[np.float64]
    terminated: bool
    truncated: bool


def build_model(config: CellConfig | None = None) -> mujoco.MjModel:
    """The cell's MuJoCo model: the scene XML with the config's timestep and sleeping."""
    cfg = config or CellConfig()
    m = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    m.opt.timestep = cfg.sim_dt
    if cfg.sleep:
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    return m


class Cell:
    """The MuJoCo sorting cell with its controller, sensing and KPIs."""

    def __init__(self, config: CellConfig | None = None) -> None:
        self.cfg = cfg = config or CellConfig()
        self.model = m = build_model(cfg)
        self.data = mujoco.MjData(m)
        self.n_sub = cfg.n_substeps
        # Name lookups, once.
        self._arm_qadr = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._arm_vadr = np.array([m.joint(j).dofadr[0] for j in ARM_JOINTS])
        self._finger_q = [m.joint(j).qposadr[0] for j in ("finger_right", "finger_left")]
        self._finger_v = [m.joint(j).dofadr[0] for j in ("finger_right", "finger_left")]
        self._jaw_act = m.actuator("jaw").id
        self._belt_q = m.joint("belt").qposadr[0]
        self._belt_v = m.joint("belt").dofadr[0]
        self._tcp = m.site("tcp").id
        self._base_z = specs.BASE_HEIGHT
        self._person_mocap = m.body_mocapid[m.body("person").id]
        self._person_geom = m.geom("person").id
        self._sep_geoms = [m.geom(g).id for g in SEPARATION_GEOMS]
        self._obj_body = [m.body(f"obj_{i}").id for i in range(specs.N_OBJECTS)]
        self._obj_geom = [m.geom(f"obj_{i}").id for i in range(specs.N_OBJECTS)]
        self._obj_qadr = [m.jnt_qposadr[m.body_jntadr[b]] for b in self._obj_body]
        self._obj_vadr = [m.jnt_dofadr[m.body_jntadr[b]] for b in self._obj_body]
        self._park = [m.body_pos[b].copy() for b in self._obj_body]
        self._kp = m.actuator_gainprm[:6, 0].copy()
        self._kv = -m.actuator_biasprm[:6, 2].copy()
        sensor_names = [m.sensor(i).name for i in range(m.nsensor)]
        adr = {n: int(m.sensor_adr[i]) for i, n in enumerate(sensor_names)}
        self._s_tau = slice(adr["tau_shoulder_pan"], adr["tau_shoulder_pan"] + 6)
        self._s_qd = slice(adr["qd_shoulder_pan"], adr["qd_shoulder_pan"] + 6)
        self._s_fj = slice(adr["f_jaw"], adr["f_jaw"] + 1)
        self._s_vj = slice(adr["v_finger_right"], adr["v_finger_right"] + 2)
        self._s_col = slice(adr["c_shoulder"], adr["c_gripper_person"] + 1)
        self._col_names = sensor_names[sensor_names.index("c_shoulder") : sensor_names.index("c_gripper_person") + 1]
        # Monitors that see the person: every arm link (they touch nothing else
        # legitimately) and the gripper's person monitor.
        self._col_person = np.array(
            [not n.startswith("c_gripper_") or n == "c_gripper_person" for n in self._col_names]
        )
        # Normal components of the surface force monitors (3 values each, normal first).
        self._s_surface = np.array(
            [adr[n] for n in ("f_belt", "f_table_high", "f_table_medium", "f_table_low", "f_table_reject")]
        )
        # Per-tick buffers.
        n = self.n_sub
        self._times: Vec = (np.arange(n, dtype=np.float64) + 1) * cfg.sim_dt
        self._sp_pos = np.zeros((n, 6))
        self._sp_vel = np.zeros((n, 6))
        self._sp_acc = np.zeros((n, 6))
        self._rec = np.zeros((n, m.nsensordata))
        self._ctrl_all = np.zeros((n, 7))
        self._kv_kp = self._kv / self._kp
        # Views into MjData, fetched once (its buffers never move).
        d = self.data
        self._qpos, self._qvel, self._ctrl, self._sensordata = d.qpos, d.qvel, d.ctrl, d.sensordata
        self._acc_buf = np.zeros((n + 1, 6))
        self._full_m = np.zeros((m.nv, m.nv))
        self._arm_block = np.ix_(self._arm_vadr, self._arm_vadr)
        self._obs_slices = {f.name: layout.OBSERVATION.slice(f.name) for f in layout.OBSERVATION.fields}
        self._obs_low, self._obs_high = layout.OBSERVATION.low, layout.OBSERVATION.high

        self._dist_fromto = np.zeros(6)
        self.interp = JointInterpolator()
        self.controller = PickPlaceController(cfg.ctrl_dt)
        self.weights = np.full(layout.N_OBJECTIVES, 1.0 / layout.N_OBJECTIVES)
        self.reset(0)

    # --- episode -----------------------------------------------------------------
    def reset(self, seed: int, weights: Vec | None = None) -> None:
        """Start a new episode; everything random is drawn from `seed`."""
        cfg, m, d = self.cfg, self.model, self.data
        if weights is not None:
            self.set_weights(weights)
        streams = np.random.SeedSequence(seed).spawn(5)
        rng_arrival, rng_person, rng_belt, rng_noise, rng_pose = (np.random.default_rng(s) for s in streams)
        mujoco.mj_resetData(m, d)
        self.parts = [Part(i, t) for i, t in enumerate(specs.OBJECT_BODY_TYPES)]
        order = rng_arrival.permutation(specs.N_OBJECTS)
        gaps = rng_arrival.exponential(1.0 / cfg.arrival_rate, size=specs.N_OBJECTS)
        for i, t in zip(order, np.cumsum(gaps), strict=True):
            p = self.parts[int(i)]
            p.arrival = float(t)
            p.spawn_x = float(rng_pose.uniform(-0.06, 0.06))
            p.spawn_yaw = float(rng_pose.uniform(-math.pi / 2, math.pi / 2))
        self._queue = sorted(self.parts, key=lambda p: p.arrival)
        for i in range(specs.N_OBJECTS):
            self._park_part(i)
        visits = person_mod.schedule(rng_person, cfg.person_first_visit, cfg.person_gap, cfg.time_cap)
        self.person = person_mod.Person(visits if cfg.person_enabled else [])
        self._rng_belt = rng_belt
        self.camera = Camera(rng_noise, cfg.sensor_noise, cfg.yaw_noise_deg)
        self.tracks: dict[int, Track] = {}
        # Arm at the ready pose, jaws open.
        q0 = self.controller.q_ready
        d.qpos[self._arm_qadr] = q0
        d.ctrl[:6] = q0
        for j in self._finger_q:
            d.qpos[j] = 0.045
        d.ctrl[6] = 0.09
        d.mocap_pos[self._person_mocap] = (*person_mod.Person.PARKED, 0.0)
        self.controller.reset()
        self.interp.reset(q0)
        self.belt_set = 0.3
        self.belt_speed = 0.3
        self.belt_disturbance = 0.0
        self.belt_travel = 0.0
        self.time = 0.0
        self.steps = 0
        self.kpi = KpiAccumulator(n_parts=specs.N_OBJECTS)
        self._prev_scores = np.zeros(layout.N_OBJECTIVES)
        self._col_last = np.full(self._s_col.stop - self._s_col.start, -math.inf)
        self._pressed_last = -math.inf
        self._contact_stop_until = -math.inf
        self._jaw_sp = 0.09
        self._last_cmd: Command | None = None
        self._grip_force = 40.0
        self.person_separation = 3.0
        self.person_radius = 3.0
        self.tcp_speed = 0.0
        self._last_acc = np.zeros(6)
        self.protective_stop = False
        self.reduced_speed = False
        self.safety_radius = 3.0
        self._override = True
        self._belt_held = False
        self.floor_brakes = 0  # moves braked at the full acceleration to keep above their floor
        mujoco.mj_forward(m, d)

    def set_weights(self, weights: Vec) -> None:
        """Preference weights shown in the observation (may change mid-episode)."""
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (layout.N_OBJECTIVES,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"weights must be {layout.N_OBJECTIVES} finite non-negative values with a positive sum")
        self.weights = w / w.sum()

    # --- parts -------------------------------------------------------------------
    def _park_part(self, i: int) -> None:
        m, d = self.model, self.data
        b, g = self._obj_body[i], self._obj_geom[i]
        m.geom_contype[g] = m.geom_conaffinity[g] = 0
        m.body_contype[b] = m.body_conaffinity[b] = 0
        m.body_gravcomp[b] = 1.0
        a = self._obj_qadr[i]
        d.qpos[a : a + 3] = self._park[i]
        d.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
        va = self._obj_vadr[i]
        d.qvel[va : va + 6] = 0.0

    def _spawn_part(self, p: Part) -> None:
        m, d = self.model, self.data
        b, g = self._obj_body[p.index], self._obj_geom[p.index]
        m.geom_contype[g] = m.body_contype[b] = OBJECT_CONTYPE
        m.geom_conaffinity[g] = m.body_conaffinity[b] = OBJECT_CONAFFINITY
        m.body_gravcomp[b] = 0.0
        a = self._obj_qadr[p.index]
        h = p.spec.dims[2] / 2
        d.qpos[a : a + 3] = (specs.BELT_X + p.spawn_x, specs.BELT_Y_ENTRY, self._base_z + h + 0.0005)
        half = p.spawn_yaw / 2
        d.qpos[a + 3 : a + 7] = (math.cos(half), 0.0, 0.0, math.sin(half))
        va = self._obj_vadr[p.index]
        d.qvel[va : va + 6] = 0.0
        d.qvel[va + 1] = self.belt_speed
        p.state = "belt"

    def part_pose(self, i: int) -> tuple[Vec, float, Vec]:
        """Position (base frame), yaw about z and the rotation matrix of part i."""
        d = self.data
        b = self._obj_body[i]
        pos = d.xpos[b] - np.array([0.0, 0.0, self._base_z])
        rot = d.xmat[b].reshape(3, 3)
        return pos, math.atan2(rot[1, 0], rot[0, 0]), rot

    def _arrivals(self) -> None:
        while self._queue and self._queue[0].arrival <= self.time:
            # Keep the minimum spacing: wait while the last part is within it of the entry.
            last = [p for p in self.parts if p.state == "belt"]
            if any(self.part_pose(p.index)[0][1] < specs.BELT_Y_ENTRY + self.cfg.min_spacing for p in last):
                return
            self._spawn_part(self._queue.pop(0))

    # --- one tick ----------------------------------------------------------------
    def step(
        self,
        action: NDArray[Any],
        protective_stop: bool = False,
        external_radius: float | None = None,
    ) -> TickResult:
        """Advance 50 ms with a [-1, 1] action; returns the vector reward.

        The safety filter (sim_client.safety) bounds the action against the nearest
        person: the simulated one, or `external_radius` (a safety scanner's reading,
        m from the base axis) when that is nearer. `protective_stop` brakes the arm
        and stops the belt (a stopped run, an emergency stop).
        """
        cfg, m, d = self.cfg, self.model, self.data
        radius = self.person_radius if external_radius is None else min(self.person_radius, external_radius)
        self.safety_radius = radius
        if cfg.safety_filter:
            verdict = filter_action(action, d.qpos[self._arm_qadr], radius)
        else:
            verdict = SafetyVerdict(bound_action(action), 1.0, None, protective_stop=False, reduced=False)
        self.reduced_speed = verdict.reduced
        settings = Settings.from_physical(layout.action_to_physical(verdict.action))
        scale = max(0.0, min(1.0, verdict.speed_scale))
        protective_stop = protective_stop or verdict.protective_stop
        self.protective_stop = protective_stop
        self._arrivals()
        self._update_person()
        self._sense()
        tcp = d.site_xpos[self._tcp] - np.array([0.0, 0.0, self._base_z])
        fq = d.qpos[self._finger_q]
        jaw_opening = float(fq[0] + fq[1])
        fj = self._rec[-1, self._s_fj] if self.steps else np.zeros(2)
        vj = d.qvel[self._finger_v]
        sensed = Sensed(
            t=self.time,
            q_setpoint=self.interp.pos,
            qd_setpoint=self.interp.vel,
            tcp_pos=tcp,
            jaw_opening=jaw_opening,
            jaw_force=float(np.mean(np.abs(fj))),
            jaw_speed=float(vj[0] + vj[1]),
            belt_speed=self.belt_speed,
            belt_travel=self.belt_travel,
            tracks={i: tr for i, tr in self.tracks.items() if self.parts[i].state in ("belt", "held")},
        )
        was_stopped = self.controller.phase == "stopped"
        protective_stop = protective_stop or self.time < self._contact_stop_until
        cmd, ev = self.controller.tick(sensed, settings, self.interp, protective_stop, scale)
        if cmd.settings is not None:
            settings = cmd.settings  # what the controller holds for this part or contact phase
        if protective_stop and not was_stopped:
            self.kpi.protective_stops += 1
        if cmd.belt_hold and not self._belt_held:
            self.kpi.belt_holds += 1
        self._belt_held = cmd.belt_hold
        belt = settings.belt_speed if verdict.belt_cap is None else min(settings.belt_speed, verdict.belt_cap)
        if protective_stop:
            belt = 0.0  # a stopped cell stops its conveyor too
        self._update_belt(0.0 if cmd.belt_hold else belt)
        # The reduced speed caps every joint at scale x the policy's limit. For a move
        # (position mode) the cap is a speed override on the path the policy's limits
        # planned, so the arm slows down along that path (sim_client.motion); tracking
        # a part (velocity mode) and a protective stop plan with the limit itself.
        override = not (cmd.brake or cmd.velocity_mode)
        if override != self._override:
            self.interp.rebase(1.0)
            self._override = override
        if cmd.brake:
            speed, accel_scale = np.ones(6), np.ones(6)
        elif cmd.velocity_mode:
            speed = settings.speed * scale
            accel_scale = np.ones(6) if scale < 1.0 else settings.speed
        else:
            speed, accel_scale = settings.speed, settings.speed
        if cmd.brake:
            # A protective stop (category 2): shed every joint's velocity at the full
            # acceleration limit, time-synchronised so the arm stays on its path, and
            # stand still. Re-targeting the position where the tick started instead made
            # the arm overshoot it and creep back for a further 0.35 s at 20-40 mm/s.
            self.interp.rate_target = 1.0
            self.interp.plan_velocity(np.zeros(6), speed, accel_scale)
        elif cmd.velocity_mode:
            self.interp.rate_target = 1.0
            self.interp.plan_velocity(cmd.qd_target, speed, accel_scale)
        else:
            self.interp.plan(cmd.q_target, cmd.qd_target, speed, cmd.min_duration, accel_scale)
            if cmd.floor is not None and self._overshoots(cmd.floor, cmd.keep_above):
                # A joint move re-targeted low over the belt while the arm comes down
                # (another part chosen, a job given up) can sweep the finger tips below
                # its target, into the belt or a part (seeds 20 014 and 20 036: 7 cm
                # down). Rise straight up instead, braking at the arm's full acceleration
                # as a protective stop does, until the move's path clears its floor.
                self.interp.plan_velocity(self._rise_velocity(), speed, np.ones(6))
                self.floor_brakes += 1
            if override and scale < 1.0:
                self.interp.cap_rate(settings.speed * scale * specs.JOINT_SPEED_LIMIT, cfg.ctrl_dt)
            else:
                self.interp.rate_target = 1.0
        self.interp.sample(self._times, self._sp_pos, self._sp_vel, self._sp_acc)
        self._grip_force = settings.grip_force
        m.actuator_forcerange[self._jaw_act] = (-settings.grip_force, settings.grip_force)
        # Servo input: position, velocity feed-forward and inverse-dynamics
        # acceleration feed-forward (M q_dd / kp), with M of the arm at this tick.
        ctrl_all = self._ctrl_all
        ctrl_all[:, :6] = self._sp_pos + self._kv_kp * self._sp_vel + (self._sp_acc @ self._arm_inertia().T) / self._kp
        jaw = self._jaw_sp
        if cmd.jaw_target > jaw and jaw < jaw_opening:
            jaw = jaw_opening  # opening starts from where the jaws are, not from the squeeze set point
        # The jaw set point ramps at the jaw speed towards its target within the tick.
        ramp = jaw + np.sign(cmd.jaw_target - jaw) * cmd.jaw_rate * self._times
        ctrl_all[:, 6] = np.minimum(ramp, cmd.jaw_target) if cmd.jaw_target > jaw else np.maximum(ramp, cmd.jaw_target)
        belt_q, belt_v, v = self._belt_q, self._belt_v, self.belt_speed
        rec, qpos, qvel, ctrl, sensordata = self._rec, self._qpos, self._qvel, self._ctrl, self._sensordata
        mj_step = mujoco.mj_step
        for k in range(self.n_sub):
            ctrl[:7] = ctrl_all[k]
            qpos[belt_q] = 0.0  # the belt surface stays put; its velocity carries the parts
            qvel[belt_v] = v
            mj_step(m, d)
            rec[k] = sensordata
        self._jaw_sp = float(ctrl_all[-1, 6])
        self.interp.advance(cfg.ctrl_dt, self._sp_pos[-1], self._sp_vel[-1], self._sp_acc[-1])
        self.belt_travel += v * cfg.ctrl_dt
        self.time += cfg.ctrl_dt
        self.steps += 1
        self._last_cmd = cmd
        self._account(ev)
        self._update_parts(ev)
        self.kpi.t = self.time
        scores = self.kpi.scores(cfg.scales)
        reward = scores - self._prev_scores
        self._prev_scores = scores
        terminated = self.kpi.resolved >= specs.N_OBJECTS
        truncated = (not terminated) and self.steps >= cfg.max_steps
        return TickResult(reward, scores, terminated, truncated)

    def _arm_inertia(self) -> Vec:
        """The 6 x 6 joint-space inertia of the arm (incl. armature) at the current state."""
        mujoco.mj_fullM(self.model, self.data, self._full_m)
        return self._full_m[self._arm_block]

    def _update_person(self) -> None:
        pos = self.person.position(self.time)
        d = self.data
        if pos is None:
            d.mocap_pos[self._person_mocap] = (*person_mod.Person.PARKED, 0.0)
        else:
            d.mocap_pos[self._person_mocap] = (pos[0], pos[1], 0.0)

    def _overshoots(self, floor: float, parts: Sequence[Obstacle] = ()) -> bool:
        """Whether the planned move takes the TCP below where it is now and below a floor.

        The floors: `floor` anywhere over the belt, and each part's own over that part.

        A part whose floor the move's own end point is under (the controller's
        choice, say a hover point beside a tall neighbour) is left out: rising
        would never clear it.
        """
        z_now = float(self.data.site_xpos[self._tcp][2] - self._base_z)
        highest = max([floor, *(o.z_min for o in parts)])
        if z_now > highest + OVERSHOOT_WATCH or self.interp.remaining <= 0.0:
            return False
        times, path = self.interp.path_points(OVERSHOOT_SAMPLES)
        points = [kin.forward(q)[:3, 3] for q in path]

        def under(o: Obstacle, t: float, p: NDArray[np.float64]) -> bool:
            near = math.hypot(float(p[0]) - o.x, float(p[1]) - (o.y + o.vy * t)) < o.radius
            return near and float(p[2]) < o.z_min - 0.002

        t_end, end = float(times[-1]), points[-1]
        watched = [o for o in parts if not under(o, t_end, end)]
        below = min(floor, z_now) - 0.002
        for t, (x, y, z) in zip(times.tolist(), points, strict=True):
            over_belt = abs(x - specs.BELT_X) < specs.BELT_HALF_WIDTH + FLOOR_REACH
            if over_belt and specs.BELT_Y_START < y < specs.BELT_Y_END and z < below:
                return True
            if z < z_now - 0.002 and any(under(o, t, np.array([x, y, z])) for o in watched):
                return True
        return False

    def _rise_velocity(self) -> NDArray[np.float64]:
        """Joint velocity that moves the TCP straight up at RISE_SPEED without turning it."""
        twist = np.array([0.0, 0.0, RISE_SPEED, 0.0, 0.0, 0.0])
        qd: NDArray[np.float64] = np.linalg.lstsq(kin.jacobian(self.interp.pos), twist, rcond=None)[0]
        return qd

    def _update_belt(self, set_point: float) -> None:
        cfg = self.cfg
        dt = cfg.ctrl_dt
        step = cfg.belt_accel * dt
        self.belt_set += min(step, max(-step, set_point - self.belt_set))
        # Ornstein-Uhlenbeck speed disturbance, clipped to +-belt_variation.
        theta, sigma, lim = 0.5, 0.5 * cfg.belt_variation, cfg.belt_variation
        dist = self.belt_disturbance - theta * self.belt_disturbance * dt
        dist += sigma * math.sqrt(dt) * self._rng_belt.standard_normal()
        self.belt_disturbance = min(lim, max(-lim, dist))
        self.belt_speed = max(0.0, self.belt_set * (1.0 + self.belt_disturbance))

    def _sense(self) -> None:
        for p in self.parts:
            if p.state != "belt":
                continue
            pos, _, rot = self.part_pose(p.index)
            if not (specs.BELT_Y_START <= pos[1] <= specs.BELT_Y_END):
                continue
            yaw, seen = visible_pose(rot, p.spec.dims)
            x, y, yw, dims = self.camera.measure(pos, yaw, seen)
            self.tracks.setdefault(p.index, Track()).update(x, y, yw, dims, self.belt_travel)

    # --- accounting --------------------------------------------------------------
    def _account(self, ev: Any) -> None:
        cfg, k, rec, d = self.cfg, self.kpi, self._rec, self.data
        dt = cfg.sim_dt
        tau = rec[:, self._s_tau]
        qd = rec[:, self._s_qd]
        power = tau * qd
        k.energy_arm_mech += float(np.maximum(power, 0.0).sum()) * dt
        k.energy_arm_copper += float((COPPER_LOSS * tau * tau).sum()) * dt
        f = rec[:, self._s_fj]
        k.energy_gripper += float((f * f).sum()) * dt * GRIPPER_PEAK_POWER / specs.GRIP_FORCE_RANGE[1] ** 2
        k.energy_belt += BELT_DRAG * self.belt_speed * cfg.ctrl_dt
        buf = self._acc_buf
        buf[0] = self._last_acc
        buf[1:] = self._sp_acc
        jerk = np.diff(buf, axis=0) / dt
        self._last_acc = self._sp_acc[-1].copy()
        k.accel_integral += float(((self._sp_acc / ACCEL_LIMIT) ** 2).sum()) * dt
        k.jerk_integral += float(((jerk / JERK_LIMIT) ** 2).sum()) * dt
        k.torque_integral += float(((tau / TORQUE_LIMIT) ** 2).sum()) * dt
        # Collisions: a monitor that fires after at least COLLISION_GAP s of silence
        # starts a new collision event (chattering contact is one event).
        col = rec[:, self._s_col] > 0
        hit: NDArray[np.bool_] = np.asarray(col.any(axis=0))
        for j in np.flatnonzero(hit):
            if self.time - self._col_last[j] > COLLISION_GAP:
                k.collisions += 1
                name = self._col_names[j]
                k.collision_kinds[name] = k.collision_kinds.get(name, 0) + 1
            self._col_last[j] = self.time
        # Touching a person trips the arm's own protective stop (contact detection),
        # which holds until the contact has been clear for a second.
        if hit[self._col_person].any():
            self._contact_stop_until = self.time + 1.0
        pressed = bool((np.abs(rec[:, self._s_surface]) > specs.CONTACT_FORCE_LIMIT).any())
        if pressed and self.time - self._pressed_last > COLLISION_GAP:
            k.collisions += 1
            k.collision_kinds["part_force"] = k.collision_kinds.get("part_force", 0) + 1
        if pressed:
            self._pressed_last = self.time

        # Safety: speed and separation monitoring against the person.
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._tcp, vel, 0)
        self.tcp_speed = float(np.linalg.norm(vel[3:]))
        ppos = self.person.position(self.time)
        if ppos is None:
            self.person_radius = self.person_separation = 3.0
        else:
            self.person_radius = math.hypot(*ppos)
            sep = 3.0
            if self.person_radius < 2.0:
                for g in self._sep_geoms:
                    sep = min(
                        sep,
                        mujoco.mj_geomDistance(self.model, d, g, self._person_geom, 3.0, self._dist_fromto),
                    )
            self.person_separation = max(0.0, float(sep))
            k.min_separation = min(k.min_separation, self.person_separation)
            if self.person_radius < specs.COLLABORATIVE_RADIUS:
                # Exposure: the person is in the collaborative zone. What the arm does
                # meanwhile is the safety objective, scored per second of exposure.
                k.exposure_s += cfg.ctrl_dt
                k.exposure_speed += self.tcp_speed / specs.REDUCED_TCP_SPEED * cfg.ctrl_dt
                allowed = 0.0 if self.person_radius < specs.RESTRICTED_RADIUS else specs.REDUCED_TCP_SPEED
                excess = max(0.0, self.tcp_speed - allowed) / specs.REDUCED_TCP_SPEED
                k.speed_penalty += excess * cfg.ctrl_dt
            if self.person_separation < specs.MIN_SEPARATION:
                gap = (specs.MIN_SEPARATION - self.person_separation) / 0.02
                k.separation_penalty += (math.exp(gap) - 1.0) * cfg.ctrl_dt
        if ev.cycle_time is not None:
            k.cycles.append(ev.cycle_time)
        if ev.classified is not None:
            part, pred = ev.classified
            k.classified += 1
            k.classified_ok += int(pred == self.parts[part].type_index)
        if ev.grasp_failed is not None:
            k.grasp_failures += 1

    def _update_parts(self, ev: Any) -> None:
        """Ground-truth outcome of each part: held, placed, misrouted, dropped or missed."""
        tcp = self.data.site_xpos[self._tcp] - np.array([0.0, 0.0, self._base_z])
        k = self.kpi
        if ev.released is not None:
            part, station, slot = ev.released
            p = self.parts[part]
            if p.state == "held":
                p.state = "free"
                p.free_since = self.time
                p.target = (station, slot)
        for p in self.parts:
            if p.state in ("queued", "placed", "misrouted", "dropped", "missed"):
                continue
            pos, yaw, rot = self.part_pose(p.index)
            h = p.spec.dims[2] / 2
            if p.state == "belt":
                # Lifted means higher than the part would stand in its present pose. The
                # nominal height called a prism tipping onto its side beside the open jaws
                # "held"; the camera stopped tracking it, and the arm closed on its stale
                # footprint 53 times (seed 61 004). A part within UPRIGHT of upright keeps
                # the nominal height: a lifted part tilts a degree or two in the jaws, and
                # the tilted box's half height would call it held a tick later.
                rest = h if rot[2, 2] > UPRIGHT else 0.5 * float(np.abs(rot[2]) @ np.asarray(p.spec.dims))
                if pos[1] > specs.BELT_Y_END + 0.03 or pos[2] < -0.05:
                    p.state = "missed"
                    k.missed += 1
                    self._park_part(p.index)
                elif np.linalg.norm(pos - tcp) < 0.04 and pos[2] > rest + 0.008:
                    p.state = "held"
            elif p.state == "held":
                if np.linalg.norm(pos - tcp) > 0.05:
                    p.state = "free"
                    p.free_since = self.time
                    p.target = None
            elif p.state == "free":
                v = self.data.qvel[self._obj_vadr[p.index] : self._obj_vadr[p.index] + 3]
                settled = float(np.linalg.norm(v)) < 0.005 and self.time - p.free_since > 0.2
                if not (settled or self.time - p.free_since > 1.5):
                    continue
                self._resolve(p, pos, yaw, h)

    def _resolve(self, p: Part, pos: Vec, yaw: float, h: float) -> None:
        k = self.kpi
        on = None
        for st, (cx, cy) in specs.STATION_XY.items():
            if abs(pos[0] - cx) <= specs.TABLE_HALF and abs(pos[1] - cy) <= specs.TABLE_HALF and abs(pos[2] - h) < 0.01:
                on = st
        on_belt = abs(pos[0] - specs.BELT_X) <= specs.BELT_HALF_WIDTH and abs(pos[2] - h) < 0.01
        if on is None or p.target is None:
            if on_belt and p.target is None and specs.BELT_Y_START < pos[1] < specs.BELT_Y_END:
                p.state = "belt"  # fell back onto the belt: it can be picked again
                return
            p.state = "dropped"
            k.dropped += 1
            return
        if on != p.spec.station:
            p.state = "misrouted"
            k.misrouted += 1
            return
        p.state = "placed"
        k.placed_ok += 1
        sx, sy = specs.station_slot(*p.target)
        err_mm = 1000.0 * math.hypot(pos[0] - sx, pos[1] - sy)
        period = p.spec.symmetry
        dyaw = (yaw - specs.PLACE_YAW + period / 2) % period - period / 2
        yaw_deg = abs(math.degrees(dyaw))
        k.pos_errors_mm.append(err_mm)
        k.yaw_errors_deg.append(yaw_deg)
        # Pose error: position plus the arc the yaw error moves the part's end through.
        k.pose_errors_mm.append(err_mm + 1000.0 * p.spec.dims[0] / 2 * abs(dyaw))
        k.placed_kinds.append(p.spec.name)

    # --- observation -------------------------------------------------------------
    def observation(self) -> NDArray[np.float32]:
        """The flat observation in layout.OBSERVATION order (SI units)."""
        d = self.data
        ob = np.zeros(layout.OBSERVATION.size, dtype=np.float32)
        sl = self._obs_slices.__getitem__
        ob[sl("joint_pos")] = d.qpos[self._arm_qadr]
        ob[sl("joint_vel")] = d.qvel[self._arm_vadr]
        fq = d.qpos[self._finger_q]
        ob[sl("gripper_opening")] = fq[0] + fq[1]
        ob[sl("gripper_force")] = float(np.mean(np.abs(self._rec[-1, self._s_fj]))) if self.steps else 0.0
        ob[sl("tcp_speed")] = self.tcp_speed
        job = self.controller.job
        tr = self.tracks.get(job.part) if job is not None else None
        if job is not None and tr is not None:
            x, y = tr.position(self.belt_travel)
            ob[sl("target_pos")] = (x, y, tr.dims[2] / 2)
            ob[sl("target_yaw")] = (math.sin(2 * tr.yaw), math.cos(2 * tr.yaw))
            ob[sl("target_dims")] = tr.dims
            ob[sl("target_valid")] = 1.0
        ob[sl("belt_speed")] = self.belt_speed
        on_belt = sum(1 for i in self.tracks if self.parts[i].state == "belt")
        ob[sl("belt_queue")] = on_belt / 5.0
        occ = self.controller.occupancy
        ob[sl("station_occupancy")] = [occ[s] / specs.STATION_CAPACITY for s in specs.STATIONS]
        ob[sl("person_separation")] = self.person_separation
        ob[sl("person_radius")] = self.person_radius
        phase = np.zeros(len(layout.PHASES), dtype=np.float32)
        phase[layout.PHASES.index(self.controller.phase)] = 1.0
        ob[sl("phase")] = phase
        ob[sl("progress")] = self.kpi.resolved / specs.N_OBJECTS
        ob[sl("elapsed")] = min(1.0, self.time / self.cfg.time_cap)
        ob[sl("weights")] = self.weights
        return np.clip(ob, self._obs_low, self._obs_high)

    def info(self) -> dict[str, Any]:
        """Raw physical KPIs and the current scores."""
        return {
            "kpis": self.kpi.summary(),
            "scores": self._prev_scores.copy(),
            "phase": self.controller.phase,
            "time": self.time,
        }
