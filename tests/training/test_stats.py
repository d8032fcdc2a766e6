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


def test_preference_coverage_regret() -> None:
    prefs = [[1 / 6] * 6, [0.5, 0.1, 0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.1, 0.5]]
    good = np.array([[0.5] * 6, [0.9, 0.5, 0.5, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, 0.5, 0.5, 0.9]])
    single = np.array([[0.6] * 6] * 3)  # one policy, best at equal weights only
    results = []
    for s in range(2):
        for algo, pts in (("apo-morl", good), ("sac", single)):
            r = _run(algo, s, 0.1)
            r["front"] = {"points": pts.tolist(), "preferences": prefs}
            results.append(r)
    rows = summarise(results)["algorithms"]
    u = lambda p, w: float(np.dot(p, w))  # noqa: E731
    assert rows["sac"]["utility_equal"] == pytest.approx(0.6)
    assert rows["sac"]["regret_equal"] == pytest.approx(0.0)
    assert rows["apo-morl"]["regret_equal"] == pytest.approx(0.1)
    # At the skewed preferences APO-MORL's points are the best; SAC's single point loses.
    want = np.mean([u(good[i], prefs[i]) - u(single[i], prefs[i]) for i in (1, 2)])
    assert rows["sac"]["regret_others"] == pytest.approx(want)
    assert rows["apo-morl"]["regret_others"] == pytest.approx(0.0)
    assert rows["sac"]["equal_preference"] == pytest.approx([1 / 6] * 6)
