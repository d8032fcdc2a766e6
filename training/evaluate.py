"""The evaluation protocol every algorithm shares, and the front metrics.

- Test seeds that nothing used for training or selection (training.seeds), the
  same for every algorithm, so that results pair by seed (common random numbers).
- Fifteen preference vectors: one objective first (0.75, the rest 0.05) for
  each of the six, equal weights, and eight drawn uniformly from the simplex.
- For every preference vector, each algorithm names the policy it would deploy
  for it; that policy runs the same episodes, with the vector in its
  observation, through sim_client.control exactly as the service runs it (a
  decision every 0.25 s, the safety filter on every tick).
- Hypervolume of the non-dominated evaluated points in the normalised objective
  space (every score in [0, 1], reference point at the origin): exact with
  moocore, cross-checked with pymoo and a Monte Carlo estimate. Also expected
  utility (EUM) over the preference set and the cardinality.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy
from sim_client.layout import N_OBJECTIVES
from training.config import ArchiveGrid
from training.interface import Deployment, Policy
from training.pareto import non_dominated
from training.seeds import TEST_SEEDS

__all__ = ["Deployment", "Policy"]  # re-exported for the baselines


def focus_preferences(first: float = 0.75) -> NDArray[np.float64]:
    """One row per objective: `first` on it, the rest shared equally."""
    rest = (1.0 - first) / (N_OBJECTIVES - 1)
    out = np.full((N_OBJECTIVES, N_OBJECTIVES), rest)
    np.fill_diagonal(out, first)
    return out


def evaluation_preferences(n: int = 15) -> NDArray[np.float64]:
    """The comparison's preferences: six with one objective first, equal weights, then uniform draws.

    The first n rows of that list (n = 15: 6 + 1 + 8).
    """
    equal = np.full((1, N_OBJECTIVES), 1.0 / N_OBJECTIVES)
    extra = max(0, n - N_OBJECTIVES - 1)
    drawn = np.random.default_rng(11).dirichlet(np.ones(N_OBJECTIVES), size=extra)
    rows = np.concatenate([focus_preferences(), equal, drawn])[:n]
    return np.asarray(rows / rows.sum(axis=1, keepdims=True))


def archive_grid(kind: ArchiveGrid = "full") -> NDArray[np.float64]:
    """APO-MORL's archive preferences (28): one objective first at 0.75 and at 0.5, equal weights,
    and every pair of objectives first (0.4 each); every weight at least 0.05.

    Interior points only: a grid point with zero weight on five objectives keeps an
    absurd policy (the slowest there is, for "safety only"), which the
    nearest-weights rule then serves to preferences near that edge. Not the
    evaluation's random draws: these fill the simplex between them.

    "coarse" keeps seven of them, each objective first at 0.75 and equal weights: the
    smoke budget's grid, which runs every code path of the race at a quarter of its cost.
    """
    if kind == "coarse":
        return np.concatenate([focus_preferences(0.75), np.full((1, N_OBJECTIVES), 1.0 / N_OBJECTIVES)])
    if kind != "full":
        raise ValueError(f"unknown archive grid {kind!r}; available: full, coarse")
    rows = [focus_preferences(0.75), focus_preferences(0.5), np.full((1, N_OBJECTIVES), 1.0 / N_OBJECTIVES)]
    for i, j in itertools.combinations(range(N_OBJECTIVES), 2):
        w = np.full(N_OBJECTIVES, 0.05)
        w[i] = w[j] = 0.4
        rows.append(w[None])
    return np.concatenate(rows)


#: Seed of the validation preferences: not the evaluation's (11), so that no test preference
#: takes part in choosing an archive entry.
VALIDATION_PREFERENCE_SEED = 2027


def validation_preferences(n: int = 2048) -> NDArray[np.float64]:
    """Uniform draws on the simplex for selection (the racing's cell check), disjoint from the evaluation's."""
    return np.asarray(np.random.default_rng(VALIDATION_PREFERENCE_SEED).dirichlet(np.ones(N_OBJECTIVES), size=n))


@dataclass(frozen=True)
class EvalProtocol:
    """How many preference points and episodes, and which seeds."""

    n_preferences: int = 15
    episodes: int = 10
    seeds: tuple[int, ...] = TEST_SEEDS

    def preferences(self) -> NDArray[np.float64]:
        return evaluation_preferences(self.n_preferences)

    def episode_seeds(self) -> tuple[int, ...]:
        return self.seeds[: self.episodes]


def preference_set(n: int, seed: int = 1) -> NDArray[np.float64]:
    """n preference vectors spread over the 6-simplex (Riesz s-energy), fixed by `seed`."""
    from pymoo.util.ref_dirs import get_reference_directions

    # The energy method needs at least as many points as objectives.
    dirs = get_reference_directions("energy", 6, max(n, 6), seed=seed)[:n]
    dirs = np.clip(dirs, 0.0, None)
    return np.asarray(dirs / dirs.sum(axis=1, keepdims=True))


class Estimate(NamedTuple):
    """Mean objective vector over episodes and its 95 % CI half-width."""

    mean: NDArray[np.float64]
    ci95: NDArray[np.float64]
    episodes: int
    kpis: dict[str, float | None]
    scores: NDArray[np.float64]  # (episodes, 6)
    collisions: NDArray[np.int64]  # (episodes,)


def ci95_halfwidth(samples: NDArray[np.float64]) -> NDArray[np.float64]:
    """Student-t 95 % half-width per column (0 for a single sample)."""
    n = len(samples)
    if n < 2:
        return np.zeros(samples.shape[1])
    t = stats.t.ppf(0.975, n - 1)
    return np.asarray(t * samples.std(axis=0, ddof=1) / math.sqrt(n))


def calibrated_coverage(stored_n: int, fresh_n: int) -> float:
    """How often a fresh mean of `fresh_n` episodes falls inside a t-interval (95 %) from `stored_n`
    episodes of the same policy when nothing is wrong: both means carry noise.

    The difference of the two means over the stored sample's sd, scaled by sqrt(1/stored_n +
    1/fresh_n), is t-distributed with stored_n - 1 degrees of freedom, and the interval's half width
    is t * sd / sqrt(stored_n). So with 30 stored and 10 fresh episodes a perfectly calibrated
    archive shows about 68 %, and the 90 % bar needs many fresh seeds (`apo-morl assess`: 100).
    """
    if stored_n < 2 or fresh_n < 1:
        raise ValueError(f"needs at least 2 stored and 1 fresh episode, got {stored_n} and {fresh_n}")
    t = float(stats.t.ppf(0.975, stored_n - 1))
    z = t / math.sqrt(stored_n) / math.sqrt(1.0 / stored_n + 1.0 / fresh_n)
    return float(2.0 * stats.t.cdf(z, stored_n - 1) - 1.0)


KPI_KEYS = (
    "placements_per_hour",
    "cycle_time_s",
    "energy_per_placement_j",
    "placement_error_mm",
    "wear_per_placement",
    "min_separation_m",
    "collisions",
    "success_rate",
)


def run_episodes(
    policy: Policy, weights: NDArray[np.float64], seeds: Sequence[int], cell: Cell
) -> list[tuple[NDArray[np.float64], dict[str, Any]]]:
    """(scores, KPIs) of `policy` with `weights` in its observation, one episode per seed, as deployed."""
    stack = DeployedPolicy(cell)
    out = []
    for seed in seeds:
        result = stack.run_episode(policy, seed, weights)
        out.append((result.scores.copy(), cell.kpi.summary()))
    return out


def evaluate(policy: Policy, weights: NDArray[np.float64], seeds: Sequence[int], cell: Cell) -> Estimate:
    """Run `policy` with `weights` in its observation on each seed."""
    episodes = run_episodes(policy, weights, seeds, cell)
    scores = np.array([e[0] for e in episodes])
    kpis = [e[1] for e in episodes]
    mean_kpis: dict[str, float | None] = {}
    for key in KPI_KEYS:
        vals = [k[key] for k in kpis if k.get(key) is not None]
        mean_kpis[key] = float(np.mean(vals)) if vals else None
    collisions = np.array([int(k["collisions"]) for k in kpis], dtype=np.int64)
    return Estimate(scores.mean(axis=0), ci95_halfwidth(scores), len(seeds), mean_kpis, scores, collisions)


def _memo_key(d: Deployment) -> object:
    """Deployments that must score the same: the same policy seeing the same observations.

    The cell is deterministic for a given seed, so a fixed-action policy, or an
    archive entry served at its own conditioning weights, is evaluated once and
    reused for every preference point that deploys it.
    """
    if d.weight_blind:
        return d.label
    if d.obs_weights is not None:
        return (d.label, np.asarray(d.obs_weights, dtype=np.float64).tobytes())
    return None


class FrontResult(NamedTuple):
    """The deployed policy's objectives at each preference point."""

    preferences: NDArray[np.float64]  # (P, 6)
    points: NDArray[np.float64]  # (P, 6) mean scores
    ci95: NDArray[np.float64]
    kpis: list[dict[str, float | None]]
    labels: list[str]  # which policy served each point
    scores: NDArray[np.float64]  # (P, episodes, 6), in protocol seed order
    collisions: NDArray[np.int64]  # (P, episodes)


def evaluate_front(
    choose: Callable[[NDArray[np.float64]], Deployment],
    protocol: EvalProtocol,
    config: CellConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> FrontResult:
    """Evaluate, at every preference vector, the policy `choose(w)` deploys for it."""
    cell = Cell(config)
    prefs = protocol.preferences()
    points, cis, kpis, labels, per_episode, collisions = [], [], [], [], [], []
    done: dict[object, Estimate] = {}
    for i, w in enumerate(prefs):
        dep = choose(w)
        key = _memo_key(dep)
        est = done.get(key) if key is not None else None
        if est is None:
            obs_w = w if dep.obs_weights is None else dep.obs_weights
            est = evaluate(dep.policy, obs_w, protocol.episode_seeds(), cell)
            if key is not None:
                done[key] = est
        label = dep.label
        points.append(est.mean)
        cis.append(est.ci95)
        kpis.append(est.kpis)
        labels.append(label)
        per_episode.append(est.scores)
        collisions.append(est.collisions)
        if progress is not None:
            progress(i + 1, len(prefs))
    return FrontResult(
        prefs, np.array(points), np.array(cis), kpis, labels, np.array(per_episode), np.array(collisions)
    )


class HypervolumeReport(NamedTuple):
    moocore: float
    pymoo: float
    monte_carlo: float
    mc_samples: int
    max_rel_disagreement: float


def hypervolume(points: NDArray[np.float64], mc_samples: int = 1_000_000, seed: int = 0) -> HypervolumeReport:
    """Hypervolume of maximised scores in [0, 1]^6 with the origin as reference, three ways."""
    import moocore
    from pymoo.indicators.hv import HV

    pts = np.asarray(points, dtype=np.float64)
    pts = pts[non_dominated(pts)] if len(pts) else pts
    if len(pts) == 0:
        return HypervolumeReport(0.0, 0.0, 0.0, mc_samples, 0.0)
    # Both libraries minimise: f = 1 - score, reference (1, ..., 1).
    f = 1.0 - pts
    ref = np.ones(pts.shape[1])
    hv_moocore = float(moocore.hypervolume(f, ref=ref))
    hv_pymoo = float(HV(ref_point=ref)(f))
    hv_mc = monte_carlo_hypervolume(pts, mc_samples, seed)
    values = np.array([hv_moocore, hv_pymoo] + ([hv_mc] if mc_samples > 0 else []))
    scale = max(hv_moocore, 1e-12)
    return HypervolumeReport(
        hv_moocore, hv_pymoo, hv_mc, mc_samples, float(np.max(np.abs(values - hv_moocore)) / scale)
    )


def monte_carlo_hypervolume(points: NDArray[np.float64], samples: int, seed: int = 0, chunk: int = 200_000) -> float:
    """Monte Carlo hypervolume by the Karp-Luby union estimator (nan for 0 samples).

    The dominated region is the union of the boxes [0, p] (origin reference). Each
    sample picks box i with probability vol_i / sum(vol), a uniform point x in it,
    and counts the c(x) boxes that contain x; sum(vol) * mean(1 / c) is unbiased
    (Bringmann and Friedrich's hypervolume FPRAS). Unlike uniform samples in the
    unit cube, no sample falls outside the front, so the relative error stays small
    for fronts whose hypervolume is near zero (9 % off at 4e6 cube samples before).
    """
    if samples <= 0:
        return math.nan
    rng = np.random.default_rng(seed)
    vols = np.prod(points, axis=1)
    total = float(vols.sum())
    if total <= 0.0:
        return 0.0
    acc = 0.0
    done = 0
    while done < samples:
        n = min(chunk, samples - done)
        box = rng.choice(len(points), size=n, p=vols / total)
        x = rng.random((n, points.shape[1])) * points[box]
        cover = np.zeros(n)
        for p in points:
            cover += np.all(x <= p, axis=1)
        acc += float(np.sum(1.0 / cover))  # cover >= 1: x lies in its own box
        done += n
    return total * acc / samples


def expected_utility(points: NDArray[np.float64], preferences: NDArray[np.float64]) -> float:
    """EUM: mean over the preference set of the best linear utility any point offers."""
    if len(points) == 0:
        return 0.0
    return float(np.mean(np.max(preferences @ points.T, axis=1)))


def front_metrics(front: FrontResult, mc_samples: int = 1_000_000) -> dict[str, Any]:
    """HV (three ways), EUM, the utility actually delivered at each point, cardinality."""
    return point_metrics(front.points, front.preferences, mc_samples)


def point_metrics(
    points: NDArray[np.float64], preferences: NDArray[np.float64], mc_samples: int = 1_000_000
) -> dict[str, Any]:
    """front_metrics on the bare arrays (a raw result's stored front can be rescored)."""
    hv = hypervolume(points, mc_samples)
    nd = non_dominated(points)
    delivered = float(np.mean(np.sum(preferences * points, axis=1)))
    return {
        "hypervolume": hv.moocore,
        "hypervolume_pymoo": hv.pymoo,
        "hypervolume_mc": hv.monte_carlo,
        "hv_mc_samples": hv.mc_samples,
        "hv_max_rel_disagreement": hv.max_rel_disagreement,
        "eum": expected_utility(points, preferences),
        "delivered_utility": delivered,
        "cardinality": len({tuple(np.round(p, 6)) for p in points[nd]}),
    }
