"""Joint trajectory generation: a jerk-limited online interpolator (Ruckig).

Each control tick the controller hands over a joint target (position and
velocity) and the limits of that tick. Ruckig plans a time-optimal,
time-synchronised trajectory from the current set point under those limits,
and the cell samples it at every physics step, as a robot controller's
interpolator does between its 20 Hz commands.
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

Vec = NDArray[np.float64]


class JointInterpolator:
    """Online jerk-limited trajectory from the current set point to a moving target."""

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
        self._holding = False

    def reset(self, q: Vec) -> None:
        """Hold still at q."""
        self.pos = np.array(q, dtype=np.float64)
        self.vel = np.zeros(self.n_dof)
        self.acc = np.zeros(self.n_dof)
        self.remaining = 0.0

    def plan(
        self, target_pos: Vec, target_vel: Vec, speed: Vec, min_duration: float = 0.0, accel: Vec | None = None
    ) -> float:
        """Plan from the current set point; returns the time to reach the target.

        `min_duration` stretches the trajectory so that it arrives no earlier,
        which is how the arm meets a moving part at the part's own time. `accel`
        overrides the acceleration and jerk scale (by default they follow `speed`):
        a safety filter lowers the speed limit but brakes with the full limits.
        """
        self._inp.minimum_duration = min_duration if min_duration > 0 else None
        try:
            return self._calculate(target_pos, target_vel, speed, self._traj, commit=True, accel=accel)
        finally:
            self._inp.minimum_duration = None

    def plan_velocity(self, target_vel: Vec, speed: Vec, accel: Vec | None = None) -> float:
        """Plan towards a joint velocity (velocity interface): used to track moving parts."""
        self._inp.control_interface = ruckig.ControlInterface.Velocity
        try:
            return self._calculate(self.pos, target_vel, speed, self._traj, commit=True, accel=accel)
        finally:
            self._inp.control_interface = ruckig.ControlInterface.Position

    def duration(self, target_pos: Vec, target_vel: Vec, speed: Vec) -> float:
        """Time the trajectory to this target would take, without committing to it."""
        return self._calculate(target_pos, target_vel, speed, self._probe, commit=False)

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
        inp.current_velocity = self.vel.tolist()
        inp.current_acceleration = self.acc.tolist()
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
                        self.remaining = float(traj.duration)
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

    def sample(self, times: Vec, out_pos: Vec, out_vel: Vec, out_acc: Vec) -> None:
        """Fill set points at `times` (s from now, increasing); beyond the end the target is held."""
        if self._holding:
            out_pos[:] = self.pos
            out_vel[:] = 0.0
            out_acc[:] = 0.0
            return
        traj = self._traj
        dur = traj.duration
        at = traj.at_time
        rows = np.array([at(t if t < dur else dur) for t in times.tolist()])  # (n, 3, dof)
        out_pos[:] = rows[:, 0]
        out_vel[:] = rows[:, 1]
        out_acc[:] = rows[:, 2]
        late = times > dur
        if late.any():
            # Past the end the target keeps moving at its final velocity.
            out_pos[late] += out_vel[late] * (times[late] - dur)[:, None]
            out_acc[late] = 0.0

    def advance(self, dt: float, pos: Vec, vel: Vec, acc: Vec) -> None:
        """Make the state at the end of the tick the new current set point."""
        self.pos = pos.copy()
        self.vel = vel.copy()
        self.acc = acc.copy()
        self.remaining = max(0.0, self.remaining - dt)
