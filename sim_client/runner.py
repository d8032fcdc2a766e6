"""Run whole episodes of the cell with any policy, and summarise their KPIs."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_client.cell import Cell
from sim_client.control import DeployedPolicy, Policy
from sim_client.kpis import score_dict

__all__ = ["EpisodeResult", "Policy", "aggregate", "run_episode"]


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    steps: int
    wall_s: float
    scores: NDArray[np.float64]
    kpis: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "steps": self.steps,
            "wall_s": self.wall_s,
            "scores": score_dict(self.scores),
            "kpis": self.kpis,
        }


def run_episode(cell: Cell, policy: Policy, seed: int, weights: NDArray[np.float64] | None = None) -> EpisodeResult:
    """One episode from reset to termination or the time cap, with the policy deciding as deployed."""
    t0 = time.perf_counter()
    result = DeployedPolicy(cell).run_episode(policy, seed, weights)
    return EpisodeResult(seed, cell.steps, time.perf_counter() - t0, result.scores, cell.kpi.summary())


#: KPIs aggregated over episodes as means (None values are skipped).
MEAN_KPIS = (
    "cycle_time_s",
    "placements_per_hour",
    "success_rate",
    "classification_accuracy",
    "placement_error_mm",
    "placement_error_p95_mm",
    "yaw_error_deg",
    "energy_per_placement_j",
    "wear_per_placement",
    "time_s",
)


def aggregate(results: list[EpisodeResult]) -> dict[str, Any]:
    """Means over episodes, with totals for counts and the minimum of the separations."""
    out: dict[str, Any] = {"episodes": len(results)}
    for key in MEAN_KPIS:
        vals = [r.kpis[key] for r in results if r.kpis.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    placed = sum(r.kpis["placed_ok"] for r in results)
    parts = sum(r.kpis["parts"] for r in results)
    out["parts"] = parts
    out["placed_ok"] = placed
    out["success_rate_overall"] = placed / parts if parts else 0.0
    for key in ("misrouted", "dropped", "missed", "collisions", "grasp_failures", "belt_holds", "protective_stops"):
        out[key] = int(sum(r.kpis[key] for r in results))
    seps = [r.kpis["min_separation_m"] for r in results if r.kpis["min_separation_m"] is not None]
    out["min_separation_m"] = min(seps) if seps else None
    out["scores_mean"] = score_dict(np.mean([r.scores for r in results], axis=0))
    steps = sum(r.steps for r in results)
    wall = sum(r.wall_s for r in results)
    out["steps"] = steps
    out["steps_per_s"] = steps / wall if wall > 0 else math.nan
    return out
