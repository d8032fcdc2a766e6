"""Speed-and-separation monitoring (ISO/TS 15066 style) applied to the 10-D action.

The filter sits between any policy and the cell. With a person in the
collaborative zone it scales the joint speed limits down until the worst-case
TCP speed they allow is at most 250 mm/s (and slows the belt so parts stay
pickable at that speed); inside the restricted zone it requests a protective
stop. It never raises a limit the policy asked for.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from sim_client import kinematics as kin
from sim_client import layout, specs

#: Belt speed cap while someone is in the collaborative zone, m/s (below the
#: reduced TCP speed, so conveyor tracking still works).
REDUCED_BELT_SPEED: Final = 0.2


@dataclass(frozen=True)
class SafetyVerdict:
    """What the cell runs: the bounded action, a speed scale on its joint limits, a belt cap."""

    action: NDArray[np.float32]
    speed_scale: float
    belt_cap: float | None
    protective_stop: bool
    reduced: bool


def worst_case_tcp_speed(q: NDArray[np.float64], speed_fractions: NDArray[np.float64]) -> float:
    """Upper bound of the TCP speed when every joint runs at its speed limit."""
    jac = kin.jacobian(q)
    lever = np.linalg.norm(jac[:3], axis=0)  # m per rad/s, joint by joint
    return float(np.sum(lever * speed_fractions * specs.JOINT_SPEED_LIMIT))


def filter_action(action: NDArray[np.floating], q: NDArray[np.float64], person_radius: float) -> SafetyVerdict:
    """Bound the action and apply the zone rules for a person at `person_radius` (m)."""
    a = np.clip(np.nan_to_num(np.asarray(action, dtype=np.float64), nan=0.0), -1.0, 1.0).astype(np.float32)
    if person_radius < specs.RESTRICTED_RADIUS:
        return SafetyVerdict(a, 0.0, 0.0, protective_stop=True, reduced=True)
    if person_radius >= specs.COLLABORATIVE_RADIUS:
        return SafetyVerdict(a, 1.0, None, protective_stop=False, reduced=False)
    phys = layout.action_to_physical(a)
    bound = worst_case_tcp_speed(q, phys[:6])
    scale = min(1.0, specs.REDUCED_TCP_SPEED / bound) if bound > 0 else 1.0
    return SafetyVerdict(a, scale, REDUCED_BELT_SPEED, protective_stop=False, reduced=True)
