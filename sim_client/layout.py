"""The observation, action and objective layouts, declared once.

Every exported policy carries these layouts (as `Layout.to_dict()`), and the
policy store refuses an archive whose layouts differ from the ones the caller
runs with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from sim_client import specs

OBJECTIVES: Final = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
N_OBJECTIVES: Final = len(OBJECTIVES)

#: Controller phases, in the order of their one-hot code in the observation.
PHASES: Final = (
    "idle",
    "approach",
    "descend",
    "grasp",
    "lift",
    "transport",
    "lower",
    "release",
    "retreat",
    "stopped",
)


@dataclass(frozen=True)
class Field:
    """A named block of a flat vector."""

    name: str
    size: int
    unit: str
    low: float
    high: float
    doc: str


@dataclass(frozen=True)
class Layout:
    """An ordered set of fields making up one flat float32 vector."""

    kind: str
    fields: tuple[Field, ...]

    @property
    def size(self) -> int:
        return sum(f.size for f in self.fields)

    @property
    def names(self) -> list[str]:
        """Flat element names, e.g. joint_pos.0 .. joint_pos.5."""
        out: list[str] = []
        for f in self.fields:
            out.extend([f.name] if f.size == 1 else [f"{f.name}.{i}" for i in range(f.size)])
        return out

    @property
    def low(self) -> NDArray[np.float32]:
        return np.concatenate([np.full(f.size, f.low, np.float32) for f in self.fields])

    @property
    def high(self) -> NDArray[np.float32]:
        return np.concatenate([np.full(f.size, f.high, np.float32) for f in self.fields])

    def slice(self, name: str) -> slice:
        """Index range of a field in the flat vector."""
        start = 0
        for f in self.fields:
            if f.name == name:
                return slice(start, start + f.size)
            start += f.size
        raise KeyError(f"{self.kind} layout has no field {name!r}")

    def to_dict(self) -> dict[str, Any]:
        """The portable form written into archive manifests."""
        units: list[str] = []
        for f in self.fields:
            units.extend([f.unit] * f.size)
        return {
            "kind": self.kind,
            "names": self.names,
            "units": units,
            "low": [float(x) for x in self.low],
            "high": [float(x) for x in self.high],
        }


TAU = 2 * np.pi
OBSERVATION: Final = Layout(
    "observation",
    (
        Field("joint_pos", 6, "rad", -TAU, TAU, "measured UR5 joint angles"),
        Field("joint_vel", 6, "rad/s", -np.pi, np.pi, "measured joint velocities"),
        Field("gripper_opening", 1, "m", 0.0, specs.JAW_STROKE, "jaw spacing"),
        Field("gripper_force", 1, "N", 0.0, 130.0, "jaw servo force"),
        Field("tcp_speed", 1, "m/s", 0.0, 3.0, "tool centre point speed"),
        Field("target_pos", 3, "m", -1.0, 1.0, "noisy position of the target part"),
        Field("target_yaw", 2, "1", -1.0, 1.0, "sin and cos of twice the noisy part yaw"),
        Field("target_dims", 3, "m", 0.0, 0.15, "noisy L, W, H of the target part"),
        Field("target_valid", 1, "1", 0.0, 1.0, "1 when a target part is tracked"),
        Field("belt_speed", 1, "m/s", 0.0, 0.6, "measured conveyor speed"),
        Field("belt_queue", 1, "1", 0.0, 1.0, "parts tracked on the belt / 5 (clipped)"),
        Field("station_occupancy", 4, "1", 0.0, 1.0, "parts on each station / capacity"),
        Field("person_separation", 1, "m", 0.0, 3.0, "nearest person to any arm link"),
        Field("person_radius", 1, "m", 0.0, 3.0, "nearest person to the base axis"),
        Field("phase", len(PHASES), "1", 0.0, 1.0, "one-hot controller phase"),
        Field("progress", 1, "1", 0.0, 1.0, "parts resolved / parts in the episode"),
        Field("elapsed", 1, "1", 0.0, 1.0, "episode time / time cap"),
        Field("weights", N_OBJECTIVES, "1", 0.0, 1.0, "preference weights, sum 1"),
    ),
)


@dataclass(frozen=True)
class ActionField:
    """One element of the action: [-1, 1] maps linearly onto [low, high].

    One speed for all six joints, not one per joint: the controller's Cartesian
    moves (tracking a part on the belt, lowering onto a table) stay straight only
    if the joints slow down together. With six independent limits a slow wrist
    bent the descent into the belt: 25 % of episodes with random constant
    settings collided, and 94 % with settings changing every 0.25 s.
    """

    name: str
    unit: str
    low: float
    high: float
    doc: str


ACTION_FIELDS: Final = (
    ActionField("speed", "1", 0.3, 1.0, "joint speed limit / 180 deg/s, all six joints alike"),
    ActionField("grip_force", "N", *specs.GRIP_FORCE_RANGE, "jaw force limit"),
    ActionField("belt_speed", "m/s", 0.1, 0.5, "conveyor speed set point"),
    ActionField("clearance", "m", 0.035, 0.15, "approach height above pick and place"),
    ActionField("release_dwell", "s", 0.0, 0.5, "settle time before the jaws open"),
)
ACTION: Final = Layout(
    "action",
    tuple(Field(a.name, 1, a.unit, -1.0, 1.0, a.doc) for a in ACTION_FIELDS),
)
ACTION_LOW: Final = np.array([a.low for a in ACTION_FIELDS])
ACTION_HIGH: Final = np.array([a.high for a in ACTION_FIELDS])


def action_to_physical(action: NDArray[np.floating[Any]]) -> NDArray[np.float64]:
    """Map a [-1, 1] action (clipped) to physical set points."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return ACTION_LOW + (a + 1.0) * 0.5 * (ACTION_HIGH - ACTION_LOW)


def physical_to_action(values: NDArray[np.floating[Any]]) -> NDArray[np.float32]:
    """Inverse of action_to_physical."""
    v = np.asarray(values, dtype=np.float64)
    return (2.0 * (v - ACTION_LOW) / (ACTION_HIGH - ACTION_LOW) - 1.0).astype(np.float32)


def layouts_dict() -> dict[str, Any]:
    """All three layouts in their portable form."""
    return {
        "observation": OBSERVATION.to_dict(),
        "action": {**ACTION.to_dict(), "physical_low": ACTION_LOW.tolist(), "physical_high": ACTION_HIGH.tolist()},
        "objectives": list(OBJECTIVES),
    }
