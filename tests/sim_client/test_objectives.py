"""Each objective moves the way the physics says when a setting changes, and measures the controller."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import stats

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig, ObjectiveScales
from sim_client.kpis import KpiAccumulator
from sim_client.runner import aggregate, run_episode

SEEDS = (500, 501)
BASE = {"speed": 0.8, "grip": 40.0, "belt": 0.3, "clearance": 0.04, "dwell": 0.1}
PERSON = layout.OBSERVATION.slice("person_radius")


class _Fixed:
    def __init__(self, **kw: float) -> None:
        p = {**BASE, **kw}
        phys = [p["speed"], p["grip"], p["belt"], p["clearance"], p["dwell"]]
        self.action = layout.physical_to_action(np.array(phys))

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.action


class _SlowNearPeople(_Fixed):
    """Full speed, except at 30 % while anyone is within 1.5 m of the base."""

    def __init__(self) -> None:
        super().__init__(speed=1.0)
        self.slow = _Fixed(speed=0.3).action

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.slow if float(obs[PERSON][0]) < 1.5 else self.action


def _run(cfg: CellConfig, policy: Any | None = None, seeds: tuple[int, ...] = SEEDS, **kw: float) -> dict[str, Any]:
    cell = Cell(cfg)
    pol = policy if policy is not None else _Fixed(**kw)
    results = [run_episode(cell, pol, s) for s in seeds]
    agg = aggregate(results)
    agg["mech_per_placement"] = np.mean(
        [r.kpis["energy_breakdown_j"]["arm_mechanical"] / max(r.kpis["placed_ok"], 1) for r in results]
    )
    agg["gripper_j"] = np.mean([r.kpis["energy_breakdown_j"]["gripper"] for r in results])
    agg["exposure_s"] = [r.kpis["exposure_s"] for r in results]
    agg["throughput"] = [r.scores[0] for r in results]
    agg["safety"] = [r.scores[5] for r in results]
    agg["collisions"] = sum(r.kpis["collisions"] for r in results)
    return agg


@pytest.fixture(scope="module")
def quiet() -> CellConfig:
    return CellConfig(person_enabled=False)


def test_faster_arm_cycles_faster_and_costs_mechanical_energy_and_wear(quiet: CellConfig) -> None:
    slow, fast = _run(quiet, speed=0.4), _run(quiet, speed=1.0)
    assert fast["cycle_time_s"] < slow["cycle_time_s"]
    assert fast["placements_per_hour"] > slow["placements_per_hour"]
    assert fast["mech_per_placement"] > slow["mech_per_placement"]
    assert fast["wear_per_placement"] > slow["wear_per_placement"]
    assert fast["scores_mean"]["cycle_time"] > slow["scores_mean"]["cycle_time"]
    assert fast["scores_mean"]["wear"] < slow["scores_mean"]["wear"]


def test_slower_transport_places_more_precisely(quiet: CellConfig) -> None:
    slow, fast = _run(quiet, speed=0.4), _run(quiet, speed=1.0)
    assert slow["placement_error_mm"] < fast["placement_error_mm"]
    assert slow["scores_mean"]["precision"] > fast["scores_mean"]["precision"]


def test_harder_grip_costs_gripper_energy(quiet: CellConfig) -> None:
    soft, hard = _run(quiet, grip=20.0), _run(quiet, grip=120.0)
    assert hard["gripper_j"] > 5 * soft["gripper_j"]
    assert hard["scores_mean"]["energy"] < soft["scores_mean"]["energy"]


def test_longer_dwell_lengthens_the_cycle(quiet: CellConfig) -> None:
    short, long = _run(quiet, dwell=0.0), _run(quiet, dwell=0.5)
    assert long["cycle_time_s"] > short["cycle_time_s"] + 0.3


def test_throughput_measures_the_arm_not_the_arrivals(quiet: CellConfig) -> None:
    # The infeed runs above what the arm can take, so a faster arm places more per
    # minute, and no seed gives the scripted controller a free full score.
    seeds = (600, 601, 602, 603)
    slow, scripted, fast = (_run(quiet, seeds=seeds, speed=s) for s in (0.5, 0.8, 1.0))
    assert min(fast["throughput"]) > max(slow["throughput"])
    assert max(scripted["throughput"]) < 0.95
    # The seed moves it less than the controller does.
    assert np.ptp(scripted["throughput"]) < np.mean(fast["throughput"]) - np.mean(slow["throughput"])


def test_every_episode_exposes_the_controller_to_a_person() -> None:
    cell = Cell(CellConfig())
    for seed in range(700, 710):
        cell.reset(seed)
        assert cell.person.visits
        assert cell.person.visits[0].start <= 10.0


#: Paired seeds for the slow-near-people comparison. 505 is the seed whose careful run
#: once pressed a part into the belt (a re-plan under the speed override; controller.py).
CAREFUL_SEEDS = tuple(range(500, 508))


def test_slowing_down_near_people_scores_higher_on_safety_and_keeps_most_of_the_throughput() -> None:
    # Paired by seed over 8 episodes (2 proved nothing: the gap is a few hundredths and a
    # seed moves it by as much). The safety filter already slows both near the person, so
    # what is left is the policy's own caution. 25 s holds every episode's first visit (it
    # starts 2-10 s in and lasts under 12 s), which is all that safety sees.
    cfg = CellConfig(time_cap=25.0)
    fast = _run(cfg, seeds=CAREFUL_SEEDS, speed=1.0)
    careful = _run(cfg, policy=_SlowNearPeople(), seeds=CAREFUL_SEEDS)
    assert fast["collisions"] == careful["collisions"] == 0
    assert all(e > 0 for e in fast["exposure_s"] + careful["exposure_s"])
    gain = np.array(careful["safety"]) - np.array(fast["safety"])
    assert stats.ttest_1samp(gain, 0.0, alternative="greater").pvalue < 0.05, gain
    assert np.mean(careful["throughput"]) >= 0.9 * np.mean(fast["throughput"])


def test_safety_is_scored_per_second_of_exposure() -> None:
    # The same behaviour for twice as long scores the same; faster in the zone scores lower.
    s = ObjectiveScales()
    one = KpiAccumulator(exposure_s=5.0, exposure_speed=2.0)
    two = KpiAccumulator(exposure_s=10.0, exposure_speed=4.0)
    faster = KpiAccumulator(exposure_s=5.0, exposure_speed=3.0)
    assert one.scores(s)[5] == pytest.approx(two.scores(s)[5])
    assert faster.scores(s)[5] < one.scores(s)[5]
    assert KpiAccumulator(exposure_s=5.0, exposure_speed=2.0, collisions=1).scores(s)[5] < one.scores(s)[5]


def test_throughput_is_correct_placements_per_minute_over_its_ceiling() -> None:
    s = ObjectiveScales()
    k = KpiAccumulator(t=60.0, placed_ok=12)
    assert k.scores(s)[0] == pytest.approx(12 / s.throughput_max)
    k2 = KpiAccumulator(t=30.0, placed_ok=12)
    assert k2.scores(s)[0] == pytest.approx(2 * k.scores(s)[0])
