"""Joint trajectory generation: a jerk-limited online interpolator (Ruckig) with a speed override.

Each control tick the controller hands over a joint target (position and
velocity) and the limits of that tick. Ruckig plans a time-optimal,
time-synchronised trajectory from the current set point under those limits,
and the cell samples it at every physics step, as a robot controller's
interpolator does between its 20 Hz commands.

The safety filter's reduced speed is a *speed override*: the trajectory is
planned with the policy's limits and played back slower (`rate`), so the arm
stays on the path it planned. Replanning with a lower velocity limit instead
makes Ruckig brake each joint on its own, which bends the path; a transport
at full speed dipped 80 mm into a station table that way when someone came in.
The override's rate falls no faster than the joints' acceleration limits allow.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import ruckig
from numpy.typing import NDArray

from sim_client import specs

#: Joint acceleration and jerk limits at full speed. A speed setting s (the
#: policy's fraction of 180 deg/s) scales the velocity, acceleration and jerk
#: limits alike, so a slow setting is gentler without being a pure time
#: scaling (which would make s = 0.1 ten times slower on every move).
ACCEL_LIMIT: Final = np.array([8.0, 8.0, 8.0, 12.0, 12.0, 12.0])
JERK_LIMIT: Final = np.array([400.0, 400.0, 400.0, 800.0, 800.0, 800.0])
MIN_TIME_SCALE: Final = 0.1
#: The override never stops time altogether (a protective stop brakes by planning).
MIN_RATE: Final = 0.01

Vec = NDArray[np.float64]


class JointInterpolator:
    """Online jerk-limited trajectory from the current set point to a moving target.

    `pos`, `vel`, `acc` are the set point in real time. The trajectory lives in
    path time; `rate` (d path time / d real time) is the speed override, which
    follows `rate_target` (set by the cell each tick) at a bounded slew.
    """

    def __init__(self, n_dof: int = 6) -> None:
        self._otg = ruckig.Ruckig(n_dof)
        self._inp = ruckig.InputParameter(n_dof)
        self._traj = ruckig.Trajectory(n_dof)
        self._probe = ruckig.Trajectory(n_dof)
        self.n_dof = n_dof
        self.pos = np.zeros(n_dof)
        self.vel = np.zeros(n_dof)
        self.acc = np.zeros(n_dof)
        self.remaining = 0.0
        self.fallbacks = 0
        self.failures = 0
        self.rate = 1.0
        self.rate_target = 1.0
        self._vel_path = np.zeros(n_dof)
        self._acc_path = np.zeros(n_dof)
        self._end: tuple[float, float, Vec, Vec] = (0.0, 1.0, np.zeros(n_dof), np.zeros(n_dof))
        self._holding = False

    def reset(self, q: Vec) -> None:
        """Hold still at q."""
        self.pos = np.array(q, dtype=np.float64)
        self.vel = np.zeros(self.n_dof)
        self.acc = np.zeros(self.n_dof)
        self._vel_path = np.zeros(self.n_dof)
        self._acc_path = np.zeros(self.n_dof)
        self.rate = self.rate_target = 1.0
        self.remaining = 0.0
        self._holding = False

    def plan(
        self, target_pos: Vec, target_vel: Vec, speed: Vec, min_duration: float = 0.0, accel: Vec | None = None
    ) -> float:
        """Plan from the current set point; returns the (real) time to reach the target.

        `min_duration` stretches the trajectory so that it arrives no earlier,
        which is how the arm meets a moving part at the part's own time. `accel`
        overrides the acceleration and jerk scale (by default they follow `speed`).
        """
        r = self._rate_for_planning()
        self._inp.minimum_duration = min_duration * r if min_duration > 0 else None
        try:
            return self._calculate(target_pos, np.asarray(target_vel) / r, speed, self._traj, True, accel) / r
        finally:
            self._inp.minimum_duration = None

    def plan_velocity(self, target_vel: Vec, speed: Vec, accel: Vec | None = None) -> float:
        """Plan towards a joint velocity (velocity interface): used to track moving parts."""
        r = self._rate_for_planning()
        self._inp.control_interface = ruckig.ControlInterface.Velocity
        try:
            return self._calculate(self.pos, np.asarray(target_vel) / r, speed, self._traj, True, accel) / r
        finally:
            self._inp.control_interface = ruckig.ControlInterface.Position

    def path_points(self, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """n evenly spaced points of the committed trajectory, its end included.

        Returns their real times from now (at the present override) and the joint positions.
        """
        traj = self._traj
        if self._holding or traj.duration <= 0.0:
            return np.zeros(n), np.tile(self.pos, (n, 1))
        at = traj.at_time
        times = np.linspace(traj.duration / n, traj.duration, n)
        return times / max(self.rate, MIN_RATE), np.array([at(t)[0] for t in times.tolist()])

    def duration(self, target_pos: Vec, target_vel: Vec, speed: Vec) -> float:
        """Real time the trajectory to this target would take, without committing to it."""
        r = self._rate_for_planning()
        return self._calculate(target_pos, np.asarray(target_vel) / r, speed, self._probe, False) / r

    def cap_rate(self, cap: Vec, horizon: float) -> None:
        """Set the override so that no joint's real velocity exceeds cap over the next `horizon` s.

        A speed limit applied this way keeps the arm on its planned path: the
        trajectory (planned with the policy's own limits) is played back only as
        much slower as the limit needs, where the path is fast, and at full rate
        where it is slow anyway.
        """
        traj = self._traj
        if self._holding:
            self.rate_target = 1.0
            return
        tau = np.linspace(0.0, horizon, 4)
        v = np.array([traj.at_time(min(t, traj.duration))[1] for t in tau.tolist()])
        v = np.vstack([v, self._vel_path])
        peak = np.max(np.abs(v), axis=0)
        self.rate_target = float(min(1.0, np.min(np.asarray(cap) / np.maximum(peak, 1e-9))))

    def rebase(self, rate: float) -> None:
        """Re-express the current set point at another override rate (the path velocity is real / rate).

        Position stays; only how path time maps to real time changes, so the set
        point's real velocity and acceleration are continuous.
        """
        r = max(MIN_RATE, float(rate))
        self._vel_path = self.vel / r
        self._acc_path = self.acc / (r * r)
        self.rate = self.rate_target = r

    def _rate_for_planning(self) -> float:
        # Targets and durations are given in real time; the plan is in path time.
        return max(MIN_RATE, self.rate_target)

    def _calculate(
        self,
        target_pos: Vec,
        target_vel: Vec,
        speed: Vec,
        traj: ruckig.Trajectory,
        commit: bool,
        accel: Vec | None = None,
    ) -> float:
        s = np.clip(speed, 0.01, 1.0)
        # Acceleration and jerk follow s over the policy's range (s >= 0.1); below it
        # only the velocity shrinks, which keeps Ruckig's durations within its
        # numerical range.
        sa = np.maximum(s, MIN_TIME_SCALE) if accel is None else np.clip(accel, MIN_TIME_SCALE, 1.0)
        vmax = s * specs.JOINT_SPEED_LIMIT
        inp = self._inp
        inp.current_position = self.pos.tolist()
        inp.current_velocity = self._vel_path.tolist()
        inp.current_acceleration = self._acc_path.tolist()
        inp.target_position = np.asarray(target_pos, dtype=np.float64).tolist()
        # A target velocity above this tick's limit is not reachable: cap it.
        inp.target_velocity = np.clip(target_vel, -0.95 * vmax, 0.95 * vmax).tolist()
        inp.target_acceleration = [0.0] * self.n_dof
        inp.max_velocity = vmax.tolist()
        # Ruckig's synchronisation can fail numerically right at a limit; then the
        # joints are planned independently, and as a last resort with a little
        # more acceleration headroom (the drives have it; the limits are soft).
        for relax in (1.0, 1.25, 2.0):
            inp.max_acceleration = (ACCEL_LIMIT * sa * relax).tolist()
            inp.max_jerk = (JERK_LIMIT * sa * relax).tolist()
            for sync in (ruckig.Synchronization.Time, ruckig.Synchronization.No):
                inp.synchronization = sync
                try:
                    result = self._otg.calculate(inp, traj)
                except (ruckig.RuckigError, ValueError):
                    # ValueError: an error code the Python binding has no enum member for.
                    continue
                if result in (ruckig.Result.Working, ruckig.Result.Finished):
                    if commit:
                        self.remaining = float(traj.duration) / self._rate_for_planning()
                        self.fallbacks += int(relax > 1.0 or sync != ruckig.Synchronization.Time)
                        self._holding = False
                    return float(traj.duration)
        # Nothing feasible (should not happen): hold the current set point this tick
        # rather than stop the cell; counted so it is never hidden.
        if commit:
            self.failures += 1
            self._holding = True
            self.remaining = 0.0
        return 0.0

    def _rates(self, n: int, dt: float) -> Vec:
        """The override's rate at each of the next n steps, slewing towards rate_target.

        The slew keeps the deceleration it adds (d rate/dt times the path velocity)
        within the joints' acceleration limits.
        """
        v = np.abs(self._vel_path)
        slew = float(np.min(ACCEL_LIMIT / np.maximum(v, 1e-6)))
        target = max(MIN_RATE, self.rate_target)
        steps = np.arange(1, n + 1) * slew * dt
        if target < self.rate:
            return np.maximum(self.rate - steps, target)
        return np.minimum(self.rate + steps, target)

    def sample(self, times: Vec, out_pos: Vec, out_vel: Vec, out_acc: Vec) -> None:
        """Fill set points at `times` (s from now, evenly spaced); beyond the end the target is held."""
        if self._holding:
            out_pos[:] = self.pos
            out_vel[:] = 0.0
            out_acc[:] = 0.0
            self._end = (0.0, self.rate, np.zeros(self.n_dof), np.zeros(self.n_dof))
            return
        n = len(times)
        dt = float(times[0])
        rates = self._rates(n, dt)
        rate_dot = np.diff(np.concatenate([[self.rate], rates])) / dt
        tau = np.cumsum(rates * dt)  # path time at each step
        traj = self._traj
        dur = traj.duration
        at = traj.at_time
        rows = np.array([at(t if t < dur else dur) for t in tau.tolist()])  # (n, 3, dof)
        pos, vel_path, acc_path = rows[:, 0], rows[:, 1].copy(), rows[:, 2].copy()
        late = tau > dur
        if late.any():
            # Past the end the target keeps moving at its final velocity.
            pos[late] += vel_path[late] * (tau[late] - dur)[:, None]
            acc_path[late] = 0.0
        out_pos[:] = pos
        out_vel[:] = rates[:, None] * vel_path
        out_acc[:] = (rates * rates)[:, None] * acc_path + rate_dot[:, None] * vel_path
        self._end = (float(tau[-1]), float(rates[-1]), vel_path[-1].copy(), acc_path[-1].copy())

    def advance(self, dt: float, pos: Vec, vel: Vec, acc: Vec) -> None:
        """Make the state at the end of the tick the new current set point."""
        tau, rate, vel_path, acc_path = self._end
        self.pos = pos.copy()
        self.vel = vel.copy()
        self.acc = acc.copy()
        self._vel_path, self._acc_path, self.rate = vel_path, acc_path, rate
        left = max(0.0, float(self._traj.duration) - tau) if not self._holding else 0.0
        self.remaining = left / max(MIN_RATE, rate)
