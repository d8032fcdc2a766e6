"""Ours and the evolutionary baselines train and evaluate end to end on the smoke budget, in a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.training.smoke import train_smoke, trained_and_evaluated

#: Ours and the evolutionary baselines; the RL baselines are in test_algorithms_rl.py.
ALGOS = ("apo-morl", "scripted", "nsga2", "spea2", "moead")


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_algo_smoke_budget(algo: str, tmp_path: Path) -> None:
    out = tmp_path / algo
    result = trained_and_evaluated(algo, out)
    if algo in ("nsga2", "spea2", "moead"):
        # The tick budget (3 000 on smoke), overshot by at most the last rollout (20 s = 400 ticks).
        assert 3_000 <= result["ticks"] <= 3_400
    if algo == "apo-morl":
        run = json.loads((out / "run.json").read_text())
        # Every grid preference has an entry; the scripted set point was raced in.
        assert len(run["archive"]) == len(run["grid"])
        assert any(e["label"] == "scripted" for e in run["archive"]) or run["refused_for_collisions"] == 0
        assert all(e["collisions"] == 0 for e in run["archive"])
        assert run["selection_ticks"] > 0 and run["learner"]["updates"] > 0
        # The utility rule reuses this run: same training, another deployment.
        res = train_smoke("apo-morl-utility", out)
        assert res.returncode == 0, res.stderr[-4000:]
        util = json.loads((out / "evaluation.json").read_text())
        assert util["ticks"] == result["ticks"]
        assert len(util["points"]) == 3


def test_utility_rule_needs_a_finished_run(tmp_path: Path) -> None:
    res = train_smoke("apo-morl-utility", tmp_path / "empty")
    assert res.returncode != 0
    assert "train apo-morl first" in res.stderr + res.stdout


def test_unknown_algo_is_refused(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "apo_morl", "train", "--algo", "magic", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode != 0
    assert "unknown algorithm" in res.stdout + res.stderr
