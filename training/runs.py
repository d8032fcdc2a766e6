"""One (algorithm, seed) run: train on the budget, evaluate with the shared protocol, write raw JSON."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from policy_store.machine import machine_info
from sim_client.config import CellConfig
from training.algorithms import ALGORITHMS, TrainRequest
from training.config import BUDGET_TICKS
from training.evaluate import EvalProtocol, FrontResult, evaluate_front, front_metrics, point_metrics
from training.provenance import code_commit

log = logging.getLogger(__name__)

#: Evaluation protocol per budget: preference points x episodes per point.
PROTOCOLS: dict[str, EvalProtocol] = {
    "smoke": EvalProtocol(n_preferences=3, episodes=1),
    "small": EvalProtocol(n_preferences=15, episodes=10),
    "full": EvalProtocol(n_preferences=15, episodes=20),
}
MC_SAMPLES = 4_000_000


def cell_config_for(budget: str | int) -> CellConfig:
    """The cell every budget runs on; smoke runs cap episodes at 20 s so they finish in seconds."""
    return CellConfig(time_cap=20.0) if budget == "smoke" else CellConfig()


def budget_ticks(budget: str | int) -> int:
    if isinstance(budget, int):
        return budget
    if budget not in BUDGET_TICKS:
        raise ValueError(f"unknown budget {budget!r}; choose one of {sorted(BUDGET_TICKS)}")
    return BUDGET_TICKS[budget]


def convergence(curve: list[dict[str, float]]) -> dict[str, Any]:
    """Episodes, ticks and wall time to reach 90 % and 95 % of the final hypervolume."""
    if not curve:
        return {"available": False}
    final = curve[-1]["hv"]
    out: dict[str, Any] = {"available": True, "final_hv": final}
    for frac in (0.9, 0.95):
        hit = next((c for c in curve if final > 0 and c["hv"] >= frac * final), curve[-1])
        key = f"to_{int(frac * 100)}"
        out[key] = {"episodes": hit["episode"], "ticks": hit["ticks"], "wall_s": hit["wall_s"]}
    return out


def run_one(
    algorithm: str,
    seed: int,
    budget: str | int,
    out_dir: Path,
    protocol: EvalProtocol | None = None,
    progress: bool = False,
    episodes: int | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train and evaluate one (algorithm, seed); returns and writes the raw result."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose one of {sorted(ALGORITHMS)}")
    ticks = budget_ticks(budget)
    proto = protocol or PROTOCOLS.get(str(budget), PROTOCOLS["small"])
    run_dir = Path(out_dir) / "runs" / algorithm / f"seed{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    cell_config = cell_config_for(budget)
    req = TrainRequest(algorithm, seed, ticks, run_dir, progress, cell_config, episodes, dict(overrides or {}))
    t0 = time.perf_counter()
    trained = ALGORITHMS[algorithm](req)
    train_wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    front = evaluate_front(trained.deploy, proto, cell_config)
    eval_wall = time.perf_counter() - t1
    metrics = front_metrics(front, MC_SAMPLES)
    result: dict[str, Any] = {
        "algorithm": algorithm,
        "seed": seed,
        "budget": budget,
        "budget_ticks": ticks,
        "overrides": dict(overrides or {}),
        "ticks_used": trained.ticks,
        "selection_ticks": trained.selection_ticks,
        "train_wall_s": train_wall,
        "eval_wall_s": eval_wall,
        "n_policies": trained.n_policies,
        "info": trained.info,
        "metrics": metrics,
        "convergence": convergence(trained.hv_curve),
        "hv_curve": trained.hv_curve,
        "protocol": {
            "n_preferences": proto.n_preferences,
            "episodes": proto.episodes,
            "seeds": list(proto.episode_seeds()),
        },
        "front": front_record(front),
        "machine": machine_info(),
        "code_commit": code_commit(),
        "cell_config_hash": cell_config.config_hash(),
    }
    raw = Path(out_dir) / "raw" / f"{algorithm}_seed{seed}.json"
    raw.parent.mkdir(parents=True, exist_ok=True)
    raw.write_text(json.dumps(result, indent=2, default=json_default))
    log.info(
        "%s seed %d: HV %.4f (train %.0f s, eval %.0f s)",
        algorithm,
        seed,
        metrics["hypervolume"],
        train_wall,
        eval_wall,
    )
    return result


def front_record(front: FrontResult) -> dict[str, Any]:
    """A front as raw files store it: per preference, the mean, CI, KPIs, label, episode scores, collisions."""
    return {
        "preferences": front.preferences.tolist(),
        "points": front.points.tolist(),
        "ci95": front.ci95.tolist(),
        "kpis": front.kpis,
        "labels": front.labels,
        "scores": front.scores.tolist(),
        "collisions": front.collisions.tolist(),
    }


def rescore(raw: Path) -> dict[str, Any]:
    """Recompute a raw result's metrics from its stored front with the current code; rewrites the file.

    The front (the measured objective vectors) is what training and evaluation
    produced; the metrics are a function of it, so a change to how they are
    computed needs no new run.
    """
    result: dict[str, Any] = json.loads(raw.read_text())
    front = result["front"]
    result["metrics"] = point_metrics(
        np.asarray(front["points"], dtype=np.float64), np.asarray(front["preferences"], dtype=np.float64), MC_SAMPLES
    )
    raw.write_text(json.dumps(result, indent=2, default=json_default))
    return result


def json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
