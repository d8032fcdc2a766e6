"""Raw physical KPIs of an episode and the six normalised objective scores.

The per-step reward is the change of the running score vector, so the reward
of an episode sums to exactly the episode's final scores, each in [0, 1].
docs/objectives.md defines every term and constant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_client.config import ObjectiveScales
from sim_client.layout import N_OBJECTIVES, OBJECTIVES


@dataclass
class KpiAccumulator:
    """Running totals over one episode."""

    t: float = 0.0
    n_parts: int = 12
    placed_ok: int = 0
    misrouted: int = 0
    dropped: int = 0
    missed: int = 0
    cycles: list[float] = field(default_factory=list)
    energy_arm_mech: float = 0.0
    energy_arm_copper: float = 0.0
    energy_gripper: float = 0.0
    energy_belt: float = 0.0
    pos_errors_mm: list[float] = field(default_factory=list)
    yaw_errors_deg: list[float] = field(default_factory=list)
    pose_errors_mm: list[float] = field(default_factory=list)
    placed_kinds: list[str] = field(default_factory=list)
    """the part kind of each entry of pose_errors_mm (training.placement_study)"""
    accel_integral: float = 0.0
    jerk_integral: float = 0.0
    torque_integral: float = 0.0
    min_separation: float = math.inf
    separation_penalty: float = 0.0
    speed_penalty: float = 0.0
    exposure_s: float = 0.0
    exposure_speed: float = 0.0
    collisions: int = 0
    collision_kinds: dict[str, int] = field(default_factory=dict)
    classified: int = 0
    classified_ok: int = 0
    protective_stops: int = 0
    grasp_failures: int = 0
    belt_holds: int = 0

    @property
    def resolved(self) -> int:
        return self.placed_ok + self.misrouted + self.dropped + self.missed

    @property
    def energy(self) -> float:
        return self.energy_arm_mech + self.energy_arm_copper + self.energy_gripper + self.energy_belt

    @property
    def wear_index(self) -> float:
        return self.accel_integral + self.jerk_integral + self.torque_integral

    def safety_cost(self, scales: ObjectiveScales) -> float:
        """Risk per second of exposure, plus the collisions (docs/objectives.md)."""
        per_s = 0.0
        if self.exposure_s > 0:
            per_s = (self.exposure_speed + self.speed_penalty + self.separation_penalty) / self.exposure_s
        return per_s + scales.collision_penalty * self.collisions

    def scores(self, s: ObjectiveScales) -> NDArray[np.float64]:
        """The six objective scores in [0, 1], higher is better, in OBJECTIVES order."""
        out = np.zeros(N_OBJECTIVES)
        n = self.placed_ok
        minutes = max(self.t, 1.0) / 60.0
        out[0] = _clip01(n / minutes / s.throughput_max)
        if self.cycles:
            c = math.fsum(self.cycles) / len(self.cycles)
            out[1] = _clip01((s.cycle_worst - c) / (s.cycle_worst - s.cycle_best))
        if n:
            e = self.energy / n
            out[2] = _clip01((s.energy_worst - e) / (s.energy_worst - s.energy_best))
            out[4] = _clip01(1.0 - (self.wear_index / n) / s.wear_worst)
        if self.pose_errors_mm:
            mean_err = math.fsum(self.pose_errors_mm) / len(self.pose_errors_mm)
            out[3] = _clip01(1.0 - mean_err / s.precision_worst)
        out[5] = math.exp(-self.safety_cost(s) / s.safety_scale)
        return out

    def summary(self) -> dict[str, Any]:
        """Physical KPIs in the units the operators use."""
        n = self.placed_ok
        placements = self.placed_ok + self.misrouted
        minutes = max(self.t, 1e-9) / 60.0
        pose = self.pose_errors_mm
        return {
            "time_s": self.t,
            "parts": self.n_parts,
            "placed_ok": n,
            "misrouted": self.misrouted,
            "dropped": self.dropped,
            "missed": self.missed,
            "success_rate": n / self.n_parts if self.n_parts else 0.0,
            "placements_per_min": n / minutes,
            "placements_per_hour": 60.0 * n / minutes,
            "cycle_time_s": float(np.mean(self.cycles)) if self.cycles else None,
            "energy_j": self.energy,
            "energy_per_placement_j": self.energy / n if n else None,
            "energy_breakdown_j": {
                "arm_mechanical": self.energy_arm_mech,
                "arm_copper": self.energy_arm_copper,
                "gripper": self.energy_gripper,
                "belt": self.energy_belt,
            },
            "placement_error_mm": float(np.mean(self.pos_errors_mm)) if self.pos_errors_mm else None,
            "placement_error_p95_mm": float(np.percentile(self.pos_errors_mm, 95)) if self.pos_errors_mm else None,
            "yaw_error_deg": float(np.mean(self.yaw_errors_deg)) if self.yaw_errors_deg else None,
            "pose_error_mm": float(np.mean(pose)) if pose else None,
            "accel_integral": self.accel_integral,
            "jerk_integral": self.jerk_integral,
            "torque_integral": self.torque_integral,
            "wear_per_placement": self.wear_index / n if n else None,
            "min_separation_m": None if math.isinf(self.min_separation) else self.min_separation,
            "separation_penalty": self.separation_penalty,
            "speed_penalty": self.speed_penalty,
            "exposure_s": self.exposure_s,
            "exposure_tcp_speed_ratio": self.exposure_speed / self.exposure_s if self.exposure_s > 0 else None,
            "collisions": self.collisions,
            "collision_kinds": dict(self.collision_kinds),
            "classification_accuracy": self.classified_ok / self.classified if self.classified else None,
            "protective_stops": self.protective_stops,
            "grasp_failures": self.grasp_failures,
            "belt_holds": self.belt_holds,
            "placements": placements,
        }


def _clip01(x: float) -> float:
    return float(min(1.0, max(0.0, x)))


def score_dict(scores: NDArray[np.float64]) -> dict[str, float]:
    return {name: float(v) for name, v in zip(OBJECTIVES, scores, strict=True)}
