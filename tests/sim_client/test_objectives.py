"""Each objective moves the way the physics says when a setting changes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.runner import aggregate, run_episode

SEEDS = (500, 501)
BASE = {"speed": 0.8, "grip": 40.0, "belt": 0.3, "clearance": 0.04, "dwell": 0.1}


class _Fixed:
    def __init__(self, **kw: float) -> None:
        p = {**BASE, **kw}
        self.action = layout.physical_to_action(
            np.array([p["speed"]] * 6 + [p["grip"], p["belt"], p["clearance"], p["dwell"]])
        )

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.action


def _run(cfg: CellConfig, **kw: float) -> dict[str, Any]:
    cell = Cell(cfg)
    results = [run_episode(cell, _Fixed(**kw), s) for s in SEEDS]
    agg = aggregate(results)
    agg["mech_per_placement"] = np.mean(
        [r.kpis["energy_breakdown_j"]["arm_mechanical"] / max(r.kpis["placed_ok"], 1) for r in results]
    )
    agg["gripper_j"] = np.mean([r.kpis["energy_breakdown_j"]["gripper"] for r in results])
    agg["speed_penalty"] = np.mean([r.kpis["speed_penalty"] for r in results])
    return agg


@pytest.fixture(scope="module")
def quiet() -> CellConfig:
    return CellConfig(person_enabled=False)


def test_faster_arm_cycles_faster_and_costs_mechanical_energy_and_wear(quiet: CellConfig) -> None:
    slow, fast = _run(quiet, speed=0.4), _run(quiet, speed=1.0)
    assert fast["cycle_time_s"] < slow["cycle_time_s"]
    assert fast["placements_per_hour"] >= slow["placements_per_hour"]
    assert fast["mech_per_placement"] > slow["mech_per_placement"]
    assert fast["wear_per_placement"] > slow["wear_per_placement"]
    assert fast["scores_mean"]["cycle_time"] > slow["scores_mean"]["cycle_time"]
    assert fast["scores_mean"]["wear"] < slow["scores_mean"]["wear"]


def test_harder_grip_costs_gripper_energy(quiet: CellConfig) -> None:
    soft, hard = _run(quiet, grip=20.0), _run(quiet, grip=120.0)
    assert hard["gripper_j"] > 5 * soft["gripper_j"]


def test_longer_dwell_lengthens_the_cycle(quiet: CellConfig) -> None:
    short, long = _run(quiet, dwell=0.0), _run(quiet, dwell=0.5)
    assert long["cycle_time_s"] > short["cycle_time_s"] + 0.3


def test_slowing_down_near_people_scores_higher_on_safety() -> None:
    cfg = CellConfig(person_mean_interval=8.0)
    slow, fast = _run(cfg, speed=0.3), _run(cfg, speed=1.0)
    assert slow["speed_penalty"] < fast["speed_penalty"]
    assert slow["scores_mean"]["safety"] > fast["scores_mean"]["safety"]
