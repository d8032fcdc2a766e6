"""`apo-morl assess`: calibration counts the pairs inside the stored CI; the report runs on a real archive."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_client.layout import OBJECTIVES, OBSERVATION
from tests.service.conftest import make_archive
from training.assess import SCRIPTED, assess, calibration_share, format_report, versus_scripted, weight_blind
from training.seeds import CALIBRATION_SEEDS


def test_calibration_counts_fresh_means_inside_the_stored_interval() -> None:
    stored = {"a": (np.full(6, 0.5), np.full(6, 0.1))}
    fresh = {"a": np.array([[0.55, 0.5, 0.7, 0.5, 0.39, 0.6], [0.55, 0.5, 0.7, 0.5, 0.39, 0.6]])}
    # inside: 0.55, 0.5, 0.5, 0.6 (edge counts); outside: 0.7, 0.39
    assert calibration_share(stored, fresh) == (4, 6)


def test_assess_runs_every_entry_and_the_scripted_set_point(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", 2)
    r = assess(archive, seeds=CALIBRATION_SEEDS[:2], workers=1)
    assert r["entries"] == 2
    assert 2 <= r["distinct_policies"] <= 3  # the scripted set point and one run per distinct entry
    assert set(r["collisions"]) == {SCRIPTED, "p000", "p001"}
    assert r["collisions"][SCRIPTED] == 0
    assert 0 <= r["calibration"]["inside"] <= r["calibration"]["pairs"] == 2 * len(OBJECTIVES)
    for name in OBJECTIVES:
        s = r["variance_split"][name]
        assert abs(s["policy"] + s["seed"] + s["residual"] - 1.0) < 1e-9 or s["total_ss"] == 0.0
    assert set(r["versus_scripted"]["per_entry"]) == {"p000", "p001"}
    assert sum(r["versus_scripted"][v] for v in ("win", "tie", "loss")) == 2
    report = format_report(r)
    assert "calibration:" in report and "against the scripted set point" in report


class _Entry:
    def __init__(self, reads_weights: bool) -> None:
        self.reads_weights = reads_weights

    def act_raw(self, obs: np.ndarray) -> np.ndarray:
        w = obs[OBSERVATION.slice("weights")]
        return np.array([0.1 + (w[0] if self.reads_weights else 0.0)], dtype=np.float32)


def test_weight_blind_tells_a_constant_from_a_preference_conditioned_policy() -> None:
    assert weight_blind(_Entry(reads_weights=False))
    assert not weight_blind(_Entry(reads_weights=True))


def test_versus_scripted_pairs_by_seed_at_the_entry_s_own_weights() -> None:
    rng = np.random.default_rng(0)
    base = rng.uniform(0.3, 0.7, size=(20, 6))  # the scripted set point on 20 seeds
    step = np.zeros(6)
    step[0], step[1] = 0.02, -0.02  # better in throughput, worse in cycle time, on every seed
    noise = rng.normal(0.0, 0.002, size=(20, 6))
    fresh = {SCRIPTED: base, "faster": base + step + noise, "same": base.copy()}
    first = [0.75, 0.05, 0.05, 0.05, 0.05, 0.05]
    second = [0.05, 0.75, 0.05, 0.05, 0.05, 0.05]
    r = versus_scripted(fresh, {"faster": first, "same": first})
    assert r["faster"]["verdict"] == "win" and r["faster"]["diff"] > 0.01
    assert r["same"] == {"diff": 0.0, "p": 1.0, "verdict": "tie"}
    # The same episodes, judged at weights that put cycle time first: a loss.
    assert versus_scripted(fresh, {"faster": second})["faster"]["verdict"] == "loss"
    # Seed-to-seed spread far larger than the gain of 0.014: a tie.
    wide = {SCRIPTED: base, "faster": base + step + rng.normal(0.0, 0.2, size=(20, 6))}
    assert versus_scripted(wide, {"faster": first})["faster"]["verdict"] == "tie"


def test_expected_inside_matches_the_plain_formula_and_a_simulation() -> None:
    from scipy import stats

    from training.assess import expected_inside
    from training.evaluate import calibrated_coverage

    rng = np.random.default_rng(3)
    sd, n_stored, n_fresh = 0.02, 30, 100
    fresh = rng.normal(0.5, sd, (n_fresh, 6))
    # A plain 30-episode CI with the fresh sample's sd: close to the t-based formula (0.917).
    ci = np.full(6, stats.t.ppf(0.975, n_stored - 1) * fresh.std(axis=0, ddof=1).mean() / np.sqrt(n_stored))
    assert expected_inside(ci, n_stored - 1, fresh) == pytest.approx(calibrated_coverage(n_stored, n_fresh), abs=0.01)
    # A narrower CI (a control variate's) is held less often by a noisy fresh mean: check by simulation.
    narrow = ci / 2
    stored_means = 0.5 + rng.normal(0.0, narrow[0] / stats.t.ppf(0.975, n_stored - 1), 20_000)
    fresh_means = 0.5 + rng.normal(0.0, sd / np.sqrt(n_fresh), 20_000)
    simulated = float(np.mean(np.abs(stored_means - fresh_means) <= narrow[0]))
    assert expected_inside(narrow, n_stored - 1, fresh) == pytest.approx(simulated, abs=0.02)
    assert simulated < calibrated_coverage(n_stored, n_fresh) - 0.05
