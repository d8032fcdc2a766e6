"""Physical facts of the cell: objects, stations and their slots.

Values come from ../shared/docs/cell-facts.md (the reference article and the
RG2/UR5 datasheets); docs/sim.md lists the choices made where it is vague.
Positions are in the robot base frame (x forward, y left, z up, origin at the
base flange of the arm, which sits 0.4 m above the floor, level with the belt
and table tops).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

BASE_HEIGHT: Final = 0.4  # m, world z of the robot base frame


@dataclass(frozen=True)
class ObjectType:
    """One kind of part on the belt."""

    name: str
    count: int
    dims: tuple[float, float, float]  # L x W x H, m
    mass: float  # kg
    station: str
    jaw_spacing: float  # m, the article's pre-grasp jaw spacing
    article_grip_force: float  # N, the article's per-object grip force

    @property
    def symmetry(self) -> float:
        """Yaw period of the part's footprint: pi/2 for a square, pi otherwise."""
        length, width, _ = self.dims
        return 1.5707963267948966 if abs(length - width) < 1e-9 else 3.141592653589793


OBJECT_TYPES: Final = (
    ObjectType("cube", 5, (0.050, 0.050, 0.050), 0.125, "high", 0.055, 40.0),
    ObjectType("long_narrow_prism", 3, (0.100, 0.030, 0.030), 0.090, "medium", 0.035, 35.0),
    ObjectType("short_wide_prism", 2, (0.060, 0.050, 0.030), 0.090, "low", 0.055, 35.0),
    ObjectType("short_thin_prism", 2, (0.070, 0.025, 0.015), 0.026, "reject", 0.030, 25.0),
)

#: Type index of each of the 12 object bodies obj_0 .. obj_11 in cell.xml.
OBJECT_BODY_TYPES: Final = tuple(i for i, t in enumerate(OBJECT_TYPES) for _ in range(t.count))
N_OBJECTS: Final = len(OBJECT_BODY_TYPES)

STATIONS: Final = ("high", "medium", "low", "reject")
#: Station table centres (x, y) in m; tops are at z = 0 in the base frame.
STATION_XY: Final = {
    "high": (0.3, 0.4),
    "medium": (0.3, -0.4),
    "low": (-0.3, -0.4),
    "reject": (-0.3, 0.4),
}
STATION_CAPACITY: Final = 10
TABLE_HALF: Final = 0.1
#: Slot offsets (dx, dy) from each table centre. Parts go down with their long
#: axis along x and the jaws closing along y, so neighbours along y are spaced
#: for the open fingers (which reach W/2 + 26 mm from a part's centre line) and
#: neighbours along x only for the parts themselves. Rows nearer the robot fill first.
STATION_SLOTS: Final = {
    "high": ((-0.065, -0.045), (0.0, -0.045), (0.065, -0.045), (-0.065, 0.045), (0.0, 0.045), (0.065, 0.045)),
    "medium": ((0.0, -0.07), (0.0, 0.0), (0.0, 0.07)),
    "low": ((0.0, -0.05), (0.0, 0.05)),
    "reject": ((0.0, -0.05), (0.0, 0.05)),
}
#: Parts are set down with their long axis along world x (yaw 0).
PLACE_YAW: Final = 0.0

# Conveyor: 1.5 m x 0.3 m, top at 0.4 m above the floor, running along +y.
BELT_X: Final = 0.56
BELT_HALF_WIDTH: Final = 0.15
BELT_Y_START: Final = -0.75
BELT_Y_END: Final = 0.75
#: Where arriving parts are set down on the belt (just inside its start).
BELT_Y_ENTRY: Final = -0.70

# Safety zones (radial distance from the base axis, m) and thresholds.
RESTRICTED_RADIUS: Final = 0.5
COLLABORATIVE_RADIUS: Final = 1.0
BARRIER_RADIUS: Final = 1.2
MIN_SEPARATION: Final = 0.1
REDUCED_TCP_SPEED: Final = 0.25  # m/s in the collaborative zone
NORMAL_TCP_SPEED: Final = 1.0
CONTACT_FORCE_LIMIT: Final = 50.0  # N

# UR5 drive limits.
JOINT_SPEED_LIMIT: Final = 3.141592653589793  # rad/s (180 deg/s), every joint
JOINT_TORQUE_LIMIT: Final = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)

# RG2 gripper.
GRIP_FORCE_RANGE: Final = (20.0, 120.0)  # N
JAW_STROKE: Final = 0.110  # m
PAD_FRICTION: Final = 0.6


def station_slot(station: str, index: int) -> tuple[float, float]:
    """Centre (x, y) of slot `index` on a station table."""
    cx, cy = STATION_XY[station]
    slots = STATION_SLOTS[station]
    ox, oy = slots[index % len(slots)]
    # Mirror y on the tables left of the robot so the first row is the nearer one.
    sy = 1.0 if cy < 0 else -1.0
    return cx + ox, cy - sy * oy


def min_grip_force(mass: float, accel: float, mu: float = PAD_FRICTION) -> float:
    """Coulomb minimum squeeze force to hold a part under vertical acceleration.

    Two pads share the load: 2 * mu * F >= m * (g + a). The article writes this as
    m * g * a / (2 mu), which is not dimensionally a force; docs/sim.md explains.
    """
    return mass * (9.81 + accel) / (2.0 * mu)
