"""Comparison statistics on hand-made samples."""

from __future__ import annotations

import numpy as np
import pytest

from training.compare import bootstrap_ci, calibration, cohens_d, summarise
from training.evaluate import calibrated_coverage


def test_cohens_d_known_value() -> None:
    a = np.array([2.0, 4.0, 6.0])
    b = np.array([1.0, 3.0, 5.0])
    assert cohens_d(a, b) == pytest.approx(0.5)


def test_bootstrap_interval_brackets_the_estimate() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 1.0, 30), rng.normal(0.0, 1.0, 30)
    lo, hi = bootstrap_ci(a, b, reps=2000)
    assert lo < cohens_d(a, b) < hi


def _calibrated_run(rng: np.random.Generator, stored_n: int, fresh_n: int, entries: int) -> dict:
    """Entries whose stored estimates and test episodes come from the same distribution."""
    from training.evaluate import ci95_halfwidth

    mu = rng.uniform(0.3, 0.9, size=(entries, 6))
    stored, scores, labels = {}, [], []
    for i in range(entries):
        s = rng.normal(mu[i], 0.05, size=(stored_n, 6))
        stored[f"e{i}"] = {"mean": s.mean(axis=0).tolist(), "ci95": ci95_halfwidth(s).tolist()}
        scores.append(rng.normal(mu[i], 0.05, size=(fresh_n, 6)))
        labels.append(f"e{i}")
    info = {"stored_estimates": stored, "certification": {"estimate_episodes": stored_n}}
    return {"info": info, "front": {"labels": labels, "scores": np.asarray(scores).tolist()}}


def test_a_calibrated_archive_shows_the_expected_coverage_not_95_percent() -> None:
    # 30 stored episodes against 10 fresh: both means are noisy, so about 68 % fall inside.
    assert calibrated_coverage(30, 10) == pytest.approx(0.685, abs=0.005)
    assert calibrated_coverage(10, 10) == pytest.approx(0.856, abs=0.005)
    assert calibrated_coverage(30, 100) == pytest.approx(0.917, abs=0.005)
    assert calibrated_coverage(30, 10**9) == pytest.approx(0.95, abs=1e-6)  # an exact fresh mean: the CI's own level
    with pytest.raises(ValueError, match="at least 2 stored"):
        calibrated_coverage(1, 10)
    # Simulated, perfectly calibrated: the observed share matches the expectation.
    cal = calibration(_calibrated_run(np.random.default_rng(1), 30, 10, entries=400))
    assert cal is not None and cal["pairs"] == 2400
    assert cal["expected"] == pytest.approx(calibrated_coverage(30, 10), abs=0.02)
    assert cal["share"] == pytest.approx(cal["expected"], abs=0.03)
    # Without a stored episode count there is no expectation to print.
    run = _calibrated_run(np.random.default_rng(2), 30, 10, entries=3)
    del run["info"]["certification"]
    cal = calibration(run)
    assert cal is not None and cal["expected"] is None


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
