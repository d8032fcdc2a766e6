"""pymoo NSGA-II, SPEA2 and MOEA/D evolving the constant set point.

Each individual is one setting of the set points held for a whole episode,
scored by one rollout on a training seed. The budget is the same tick budget as
every other algorithm. After training, the final non-dominated individuals get
the same selection as APO-MORL's archive: each runs the selection seeds (10
episodes, common to all), one with a collision is dropped, and for a requested
preference w the deployed individual is the one with the best w . (its
selection mean). Without that step an individual would be chosen on the luck of
its one training episode.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymoo.algorithms.moo.moead import MOEAD
from pymoo.algorithms.moo.nsga2 import NSGA2
from pymoo.algorithms.moo.spea2 import SPEA2
from pymoo.core.callback import Callback
from pymoo.core.problem import ElementwiseProblem
from pymoo.core.termination import Termination
from pymoo.optimize import minimize
from pymoo.util.ref_dirs import get_reference_directions

from sim_client.cell import Cell
from sim_client.control import DeployedPolicy
from sim_client.layout import ACTION, N_OBJECTIVES
from sim_client.scripted import scripted_action
from training.apo_morl import ticks_per_episode
from training.evaluate import Deployment, hypervolume, run_episodes
from training.interface import Trained, TrainRequest
from training.seeds import SELECTION_SEEDS, train_seed

#: Selection episodes per final individual (as many as behind an APO-MORL archive entry).
SELECTION_EPISODES = 10

EQUAL = np.full(N_OBJECTIVES, 1.0 / N_OBJECTIVES)


class FixedAction:
    def __init__(self, action: NDArray[np.floating]) -> None:
        self.action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        return self.action


class CellProblem(ElementwiseProblem):
    """Minimise 1 - scores of one rollout with the fixed action x."""

    def __init__(self, cell: Cell, seed: int, budget_ticks: int | None = None) -> None:
        super().__init__(n_var=ACTION.size, n_obj=N_OBJECTIVES, xl=-1.0, xu=1.0)
        self.cell = cell
        self.seed = seed
        self.budget_ticks = budget_ticks
        self.evaluations = 0
        self.ticks = 0
        self.unscored = 0

    def _evaluate(self, x: NDArray[np.float64], out: dict[str, Any], *args: Any, **kwargs: Any) -> None:
        if self.budget_ticks is not None and self.ticks >= self.budget_ticks:
            # The budget ran out inside a generation: the rest of it scores zero
            # (dominated by every rolled-out individual) instead of costing ticks.
            self.unscored += 1
            out["F"] = np.ones(N_OBJECTIVES)
            return
        r = DeployedPolicy(self.cell).run_episode(FixedAction(x), train_seed(self.seed, self.evaluations), EQUAL)
        self.evaluations += 1
        self.ticks += self.cell.steps
        out["F"] = 1.0 - r.scores


class TickBudget(Termination):
    """Stop once the rollouts have used the environment-tick budget (episodes vary in length)."""

    def __init__(self, budget_ticks: int) -> None:
        super().__init__()  # pymoo deep-copies the termination, so it holds no reference to the cell
        self.budget_ticks = budget_ticks

    def _update(self, algorithm: Any) -> float:
        return min(1.0, algorithm.problem.ticks / self.budget_ticks)


class _Curve(Callback):
    def __init__(self, problem: CellProblem) -> None:
        super().__init__()
        self.problem = problem
        self.curve: list[dict[str, float]] = []
        self.t0 = time.perf_counter()

    def notify(self, algorithm: Any) -> None:
        f = algorithm.pop.get("F")
        self.curve.append(
            {
                "episode": self.problem.evaluations,
                "ticks": self.problem.ticks,
                "wall_s": time.perf_counter() - self.t0,
                "hv": hypervolume(1.0 - f, mc_samples=0).moocore,
            }
        )


def train(req: TrainRequest, name: str) -> Trained:
    cell = Cell(req.cell_config)
    problem = CellProblem(cell, req.seed, req.ticks)
    # Only sizes the population now; the run stops on ticks (TickBudget).
    n_evals = max(4, req.ticks // ticks_per_episode(req.cell_config))
    pop = int(max(N_OBJECTIVES, min(20, n_evals // 5)))  # MOEA/D needs a direction per objective at least
    # The same prior knowledge APO-MORL's actor starts from: the scripted set point is
    # one individual of the first population; the rest are uniform.
    x0 = np.random.default_rng(req.seed).uniform(-1.0, 1.0, size=(pop, ACTION.size))
    x0[0] = scripted_action()
    if name == "nsga2":
        algo: Any = NSGA2(pop_size=pop, sampling=x0)
    elif name == "spea2":
        algo = SPEA2(pop_size=pop, sampling=x0)
    elif name == "moead":
        ref = get_reference_directions("energy", N_OBJECTIVES, pop, seed=1)
        algo = MOEAD(ref, n_neighbors=max(2, min(pop - 1, 5)), prob_neighbor_mating=0.7, sampling=x0)
    else:
        raise ValueError(f"unknown pymoo algorithm {name!r}")
    curve = _Curve(problem)
    t0 = time.perf_counter()
    res = minimize(problem, algo, termination=TickBudget(req.ticks), seed=req.seed, callback=curve, verbose=False)
    wall = time.perf_counter() - t0
    xs = np.atleast_2d(res.X)
    train_scores = 1.0 - np.atleast_2d(res.F)
    # Smoke runs re-run the front on 2 selection seeds, not 10: the same path, a fifth of the cost.
    selected, scores, selection_ticks, dropped = select(xs, cell, 2 if req.is_smoke else SELECTION_EPISODES)
    np.savez(front_path(req.out_dir, name), x=xs, train_scores=train_scores, selected=selected, scores=scores)
    if not len(selected):
        raise RuntimeError(f"{name}: every final individual collided on the selection seeds")
    return Trained(
        front_deploy(selected, scores),
        problem.ticks,
        wall,
        curve.curve,
        {
            "evaluations": problem.evaluations,
            "unscored": problem.unscored,
            "pop_size": pop,
            "final_individuals": len(xs),
            "dropped_for_collisions": dropped,
        },
        n_policies=len(selected),
        selection_ticks=selection_ticks,
    )


def front_path(run_dir: Path, name: str) -> Path:
    """Where a run keeps its final individuals, the selected ones and their selection means."""
    return run_dir / f"{name}_front.npz"


def front_deploy(
    selected: NDArray[np.float64], scores: NDArray[np.float64]
) -> Callable[[NDArray[np.float64]], Deployment]:
    """For a preference w, the selected individual with the best w . (its selection mean)."""
    policies = [FixedAction(x) for x in selected]

    def deploy(w: NDArray[np.float64]) -> Deployment:
        i = int(np.argmax(scores @ w))
        return Deployment(policies[i], f"individual{i}", weight_blind=True)

    return deploy


def deploy_from_front(run_dir: Path, name: str) -> Callable[[NDArray[np.float64]], Deployment]:
    """A finished run's deployment rule again, from its stored front (training.redeploy)."""
    path = front_path(run_dir, name)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: no finished {name} run in {run_dir}")
    with np.load(path) as front:
        return front_deploy(front["selected"], front["scores"])


def select(
    xs: NDArray[np.float64], cell: Cell, episodes: int = SELECTION_EPISODES
) -> tuple[NDArray[np.float64], NDArray[np.float64], int, int]:
    """The final individuals re-run on the selection seeds: (kept set points, their mean scores, ticks, dropped)."""
    kept, means, ticks, dropped = [], [], 0, 0
    seeds = SELECTION_SEEDS[:episodes]
    for x in xs:
        runs = run_episodes(FixedAction(x), EQUAL, seeds, cell)
        ticks += sum(int(k["time_s"] / cell.cfg.ctrl_dt + 0.5) for _, k in runs)
        if any(k["collisions"] for _, k in runs):
            dropped += 1
            continue
        kept.append(x)
        means.append(np.mean([s for s, _ in runs], axis=0))
    d = xs.shape[1] if xs.ndim == 2 else ACTION.size
    return (
        np.array(kept).reshape(-1, d),
        np.array(means).reshape(-1, N_OBJECTIVES),
        ticks,
        dropped,
    )
