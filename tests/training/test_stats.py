"""Comparison statistics on hand-made samples."""

from __future__ import annotations

import numpy as np
import pytest

from training.compare import bootstrap_ci, cohens_d, summarise


def test_cohens_d_known_value() -> None:
    a = np.array([2.0, 4.0, 6.0])
    b = np.array([1.0, 3.0, 5.0])
    assert cohens_d(a, b) == pytest.approx(0.5)


def test_bootstrap_interval_brackets_the_estimate() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 1.0, 30), rng.normal(0.0, 1.0, 30)
    lo, hi = bootstrap_ci(a, b, reps=2000)
    assert lo < cohens_d(a, b) < hi


def _run(algo: str, seed: int, hv: float) -> dict:
    pts = np.full((3, 6), 0.5).tolist()
    return {
        "algorithm": algo,
        "seed": seed,
        "ticks_used": 10,
        "train_wall_s": 1.0,
        "metrics": {"hypervolume": hv, "eum": 0.5, "cardinality": 1, "hv_max_rel_disagreement": 0.001},
        "convergence": {"available": False},
        "front": {"points": pts},
    }


def test_summary_reports_losses_honestly() -> None:
    results = [_run("apo-morl", s, 0.10 + 0.001 * s) for s in range(5)]
    results += [_run("nsga2", s, 0.20 + 0.001 * s) for s in range(5)]
    results += [_run("ppo", s, 0.05 + 0.001 * s) for s in range(5)]
    summary = summarise(results)
    vs = summary["vs_reference"]
    assert vs["nsga2"]["apo_morl_wins"] is False and vs["nsga2"]["improvement_pct"] < 0
    assert vs["ppo"]["apo_morl_wins"] is True and vs["ppo"]["improvement_pct"] > 0
    assert vs["ppo"]["mannwhitney_p_bonferroni"] == pytest.approx(min(1.0, 2 * vs["ppo"]["mannwhitney_p"]))
    assert summary["algorithms"]["apo-morl"]["hv_cv"] > 0
