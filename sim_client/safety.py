"""Speed-and-separation monitoring (ISO/TS 15066 style) between any policy and the cell.

The cell runs this filter on every tick, in training, in evaluation and in the
service alike (docs/sim.md, "Safety filter"). It reads the radial distance of
the nearest person from the base axis (the simulated person, or a safety
scanner's reading that the service passes in) and:

- inside the restricted zone (< 0.5 m) requests a protective stop;
- inside the warning field (< WARNING_RADIUS) scales the joint speed limit by
  the factor that brings the worst-case TCP speed of *full* speed down to
  250 mm/s at the current pose (so whatever the policy asks, the bound holds,
  and a slower setting stays proportionally slower, like a speed override in a
  robot's reduced mode), and caps the belt so parts stay pickable at that speed. The warning field reaches
  beyond the collaborative zone (1.0 m) by the distance a person covers while
  the arm brakes, so the arm is already slow when someone enters the zone;
- never raises a limit the policy asked for.

The speed limit drops at once. A move in progress slows down along its own path
(a speed override in sim_client.motion, at the joints' full acceleration), so
the reduction never bends it into a table; tracking a part brakes with the full
acceleration too. That is what bounds the time above 250 mm/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from sim_client import kinematics as kin
from sim_client import specs
from sim_client.motion import ACCEL_LIMIT, JERK_LIMIT

#: Belt speed cap while someone is in the warning field, m/s (below the reduced
#: TCP speed, so conveyor tracking still works).
REDUCED_BELT_SPEED: Final = 0.2
#: Approach speed of a person for separation distances (ISO 13855), m/s.
HUMAN_SPEED: Final = 1.6
#: Reaction time: the filter acts on the next 50 ms tick, s.
REACTION_TIME: Final = 0.05
#: Time to shed a joint's speed, s: the longest any joint takes to stop from its top
#: speed under its acceleration and jerk limits (sim_client.motion): 180 deg/s at
#: 8 rad/s^2 is 0.393 s, plus 2 a / j = 0.04 s to swing the acceleration from +a to
#: -a. It bounds both the protective stop (every joint to rest) and the reduced mode
#: (every joint to its reduced share of that speed). The previous 0.25 s was derived
#: for a 1.1 m/s TCP; entering the zone when the TCP was fastest (1.2-2.2 m/s) took
#: up to 0.35 s to reach 250 mm/s (tests/sim_client/test_safety.py, 20 seeds).
BRAKE_TIME: Final = float(specs.JOINT_SPEED_LIMIT / ACCEL_LIMIT[0] + 2 * ACCEL_LIMIT[0] / JERK_LIMIT[0])
#: Longest time from a person entering the restricted zone to the arm at rest, s.
PROTECTIVE_STOP_TIME: Final = REACTION_TIME + BRAKE_TIME
#: Radius at which the reduced speed starts: the collaborative zone plus the
#: distance a person covers during the reaction and braking time.
WARNING_RADIUS: Final = specs.COLLABORATIVE_RADIUS + HUMAN_SPEED * (REACTION_TIME + BRAKE_TIME)


def zone(radius: float | None) -> str:
    """The zone a separation distance lies in: restricted, collaborative, warning or clear."""
    if radius is None:
        return "clear"
    if radius < specs.RESTRICTED_RADIUS:
        return "restricted"
    if radius < specs.COLLABORATIVE_RADIUS:
        return "collaborative"
    return "warning" if radius < WARNING_RADIUS else "clear"


@dataclass(frozen=True)
class SafetyVerdict:
    """What the cell runs: the bounded action, a scale on its speed limit, a belt cap."""

    action: NDArray[np.float32]
    speed_scale: float
    belt_cap: float | None
    protective_stop: bool
    reduced: bool


def worst_case_tcp_speed(q: NDArray[np.float64], speed_fractions: NDArray[np.float64] | float) -> float:
    """Upper bound of the TCP speed when every joint runs at its speed limit (fractions of 180 deg/s)."""
    jac = kin.jacobian(q)
    lever = np.linalg.norm(jac[:3], axis=0)  # m per rad/s, joint by joint
    return float(np.sum(lever * np.broadcast_to(speed_fractions, (6,)) * specs.JOINT_SPEED_LIMIT))


def bound_action(action: NDArray[np.floating]) -> NDArray[np.float32]:
    """The action clipped to [-1, 1], with NaN as the middle of the range."""
    return np.clip(np.nan_to_num(np.asarray(action, dtype=np.float64), nan=0.0), -1.0, 1.0).astype(np.float32)


def filter_action(action: NDArray[np.floating], q: NDArray[np.float64], person_radius: float) -> SafetyVerdict:
    """Bound the action and apply the zone rules for a person at `person_radius` (m)."""
    a = bound_action(action)
    if person_radius < specs.RESTRICTED_RADIUS:
        return SafetyVerdict(a, 0.0, 0.0, protective_stop=True, reduced=True)
    if person_radius >= WARNING_RADIUS:
        return SafetyVerdict(a, 1.0, None, protective_stop=False, reduced=False)
    bound = worst_case_tcp_speed(q, 1.0)
    scale = min(1.0, specs.REDUCED_TCP_SPEED / bound) if bound > 0 else 1.0
    return SafetyVerdict(a, scale, REDUCED_BELT_SPEED, protective_stop=False, reduced=True)
